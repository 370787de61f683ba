#!/usr/bin/env bash
# How stale the tasks a learner trains on are, and what PPO's clip makes of
# them: for each actor count, a real learner (release build, loopback) with
# no staleness cut-off (--max-policy-lag 1000) and that many actors, for
# SECONDS of training; then the policy-lag histogram (Prometheus
# bimrl_policy_lag) and the clip fraction by lag (metrics.csv columns
# clipfrac_lag*, step-weighted means over the run's updates).
# Usage: scripts/measure-policy-lag.sh [SECONDS] [ACTOR_COUNTS] [ENVS_PER_ACTOR]
#   e.g. scripts/measure-policy-lag.sh 240 "1 4" 64
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
secs=${1:-240}
counts=${2:-"1 4"}
envs=${3:-64}
env_id=${ENV_ID:-MiniGrid-MultiRoom-N4-S5-v1}
source scripts/loopback-cluster.sh
printf '%-7s %-8s %-9s %-10s %-40s %s\n' actors updates lag_mean lag_max "tasks with lag 0/1/2/3/4+ (share)" "clip fraction at lag 0/1/2/3/4+"
for n in $counts; do
    dir=$work/actors-$n
    mkdir -p "$dir"
    "$bin/learner" --port 0 --metrics-port 0 --run-dir "$dir" --env "$env_id" \
        --max-policy-lag 1000 --checkpoint-every 0 >"$dir/learner.out" 2>"$dir/learner.err" &
    lp=$!; pids+=("$lp")
    port=$(port_from "$dir" learner.addr)
    mport=$(port_from "$dir" metrics.addr)
    for i in $(seq 1 "$n"); do
        "$bin/actor" --learner-addr "http://127.0.0.1:$port" --num-envs "$envs" \
            --actor-id "lag-$n-$i" >"$dir/actor-$i.out" 2>"$dir/actor-$i.err" &
        pids+=("$!")
    done
    sleep "$secs"
    metrics=$(curl -fsS "http://127.0.0.1:$mport/metrics" || true)
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    pids=()
    python3 - "$dir/metrics.csv" "$n" <<'PY' "$metrics"
import csv, math, sys
path, n, metrics = sys.argv[1], sys.argv[2], sys.argv[3]
buckets = {}
for line in metrics.splitlines():
    if line.startswith("bimrl_policy_lag_bucket"):
        le = line.split('le="')[1].split('"')[0]
        buckets[le] = float(line.split()[-1])
total = buckets.get("+Inf", 0.0)
cum = [buckets.get(k, 0.0) for k in ("0", "1", "2", "3")]
counts = [cum[0]] + [cum[i] - cum[i - 1] for i in range(1, 4)] + [total - cum[3]]
rows = list(csv.DictReader(open(path)))
def mean(col):
    v = [float(r[col]) for r in rows if r.get(col) not in (None, "") and not math.isnan(float(r[col]))]
    return sum(v) / len(v) if v else float("nan")
clip = [mean(c) for c in ("clipfrac_lag0", "clipfrac_lag1", "clipfrac_lag2", "clipfrac_lag3", "clipfrac_lag4plus")]
share = "/".join(f"{c / total:.2f}" if total else "-" for c in counts)
print(f"{n:<7} {len(rows):<8} {mean('policy_lag_mean'):<9.2f} {max((float(r['policy_lag_max']) for r in rows), default=float('nan')):<10.0f} {share:<40} " + "/".join("-" if math.isnan(c) else f"{c:.2f}" for c in clip))
PY
done
