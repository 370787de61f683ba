#!/usr/bin/env bash
# End-to-end speed of the distributed system on this machine, both phases
# against a real learner on loopback (release build):
#   1. train:   1 actor + a training learner (default config: full BIMRL on
#               MultiRoom-N4-S5-v1), frames/s trained and the trainer's time
#               split (update / publish / receive, from its metrics);
#   2. actor:   1 actor against `learner --discard` (accepts and drops every
#               task, so the actor is the bottleneck), frames/s delivered.
# Usage: scripts/bench-distributed.sh [SECONDS] [NUM_ENVS] [ENV_ID] [VARIANT]
# UPDATE_THREADS=N (default 1) passes --update-threads N to the training
# learner (its update split by lanes over N threads).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
secs=${1:-60}
num_envs=${2:-16}                 # the default config's sampler.num_envs
env_id=${3:-MiniGrid-MultiRoom-N4-S5-v1}
variant=${4:-bimrl}
source scripts/loopback-cluster.sh

scrape() { curl -fsS "http://127.0.0.1:$1/metrics" 2>/dev/null || true; }
value() { awk -v k="$2" '$1 == k { print $2 }' <<<"$1"; }

# phase NAME EXTRA_LEARNER_FLAGS...: prints "frames seconds" between the first
# and the last change of the frame counter within $secs seconds, and keeps the
# last scrape.
phase() {
    local name=$1; shift
    local dir=$work/$name
    mkdir -p "$dir"
    "$bin/learner" --port 0 --metrics-port 0 --run-dir "$dir" --env "$env_id" \
        --variant "$variant" --checkpoint-every 0 "$@" >"$dir/learner.out" 2>"$dir/learner.err" &
    local lp=$!; pids+=("$lp")
    local port mport
    port=$(port_from "$dir" learner.addr)
    mport=$(port_from "$dir" metrics.addr)
    "$bin/actor" --learner-addr "http://127.0.0.1:$port" --num-envs "$num_envs" \
        >"$dir/actor.out" 2>"$dir/actor.err" &
    local ap=$!; pids+=("$ap")
    local f0=0
    for _ in $(seq 1 1200); do
        f0=$(value "$(scrape "$mport")" bimrl_frames_total); f0=${f0:-0}
        [[ $f0 -gt 0 ]] && break
        sleep 0.5
    done
    # The frame counter moves in whole updates while training: measure
    # between two moments it moved (polled every 0.25 s), not over a fixed
    # window, so the rate is not quantised to one update per window.
    local t0; t0=$(date +%s.%N)
    local end; end=$(echo "$t0 + $secs" | bc -l)
    local f1=$f0 t1=$t0 text now f
    while :; do
        sleep 0.25
        text=$(scrape "$mport")
        now=$(date +%s.%N)
        f=$(value "$text" bimrl_frames_total); f=${f:-$f1}
        if [[ $f -gt $f1 ]]; then f1=$f; t1=$now; fi
        (( $(echo "$now >= $end" | bc -l) )) && break
    done
    kill "$ap" "$lp" 2>/dev/null || true
    wait "$ap" "$lp" 2>/dev/null || true
    echo "$((f1 - f0)) $(echo "$t1 - $t0" | bc -l)"
    printf '%s\n' "$text" >"$dir/last.metrics"
}

update_threads=${UPDATE_THREADS:-1}
echo "[bench] $variant on $env_id, 1 actor x $num_envs envs, ${secs}s per phase, $(getconf _NPROCESSORS_ONLN) cores, $update_threads update thread(s)"
read -r tf ts < <(phase train --update-threads "$update_threads")
shares=$(grep '^bimrl_learner_time_share' "$work/train/last.metrics" || true)
updates=$(value "$(cat "$work/train/last.metrics")" bimrl_updates_total)
read -r af as < <(phase actor --discard)
printf '[bench] end-to-end (actor + training learner): %8.1f frames/s  (%s frames in %.1f s, %s updates)\n' \
    "$(echo "$tf / $ts" | bc -l)" "$tf" "$ts" "${updates:-0}"
printf '[bench] actor only (learner --discard):       %8.1f frames/s  (%s frames in %.1f s)\n' \
    "$(echo "$af / $as" | bc -l)" "$af" "$as"
echo "[bench] trainer time share (whole run; receive = waiting for + dequeuing tasks, publish = export + broadcast):"
sed 's/^bimrl_learner_time_share{section="\(.*\)"} /  \1 /' <<<"$shares"
