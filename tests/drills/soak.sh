#!/usr/bin/env bash
# Drill (issue 14.1): soak with churn. A learner and 3 actors on loopback for
# MINUTES; every ~45 s one actor is SIGKILLed and started again, every ~5 min
# (once in a short run) one is SIGSTOPped for 60 s, and the learner is
# SIGTERMed and resumed once (at 40% of the run; at 60 s in runs under 10
# minutes, so the resumed learner lives long enough to settle). Every 10 s the
# learner's metrics are sampled, and every second its RSS and open file
# descriptors.
#
# Pass:
#   - RSS growth after warm-up < 5% (in the resumed learner: the floor, the
#     lowest sample, of the last 15% of the run against the floor of the 15%
#     after its warm-up, the first quarter of its life but at least 120 s).
#     The learner runs with glibc's mmap threshold pinned at its initial
#     128 KiB (MALLOC_MMAP_THRESHOLD_, which also stops the dynamic trim
#     threshold), so a freed tensor's pages go back to the system and the
#     RSS between updates is the memory still live: a leak raises that
#     floor. With the dynamic threshold (the default) a fresh learner's RSS
#     swings ~15% between updates while the threshold rises and then climbs
#     in steps to a high-water mark for ~10 minutes (the 30-minute soak),
#     which no short run can tell from a leak; peaks are no measure either,
#     as a sample taken during an update holds its graph (+100-120 MiB);
#   - descriptors flat (the last 15%'s maximum at most 3 above the maximum of
#     the window after warm-up: one in-flight reconnect per actor);
#   - no panic in any log; policy versions never go down (also across the
#     restart);
#   - frame accounting exact: with the actors stopped and the learner idle,
#     bimrl_frames_total equals the sum of the task lengths in the run's
#     tasks.csv (one row per trained task) and metrics.csv's last frames, and
#     no (actor, incarnation, sequence) is in tasks.csv twice.
# Prints a summary table and writes the series (1 s; metrics every 10 s) as CSV.
#
# Usage: tests/drills/soak.sh [--minutes N] [--csv FILE] [--variant V]
#   (default 30 minutes, BIMRL on MiniGrid-Empty-5x5-v0 with small updates;
#   the test command runs --minutes 5, the shortest run whose windows after
#   warm-up do not overlap).
set -euo pipefail
DRILL=soak
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

minutes=30
csv=""
variant=bimrl
while (($#)); do
    case $1 in
        --minutes) minutes=${2:?--minutes needs a value}; shift ;;
        --csv) csv=${2:?--csv needs a file}; shift ;;
        --variant) variant=${2:?--variant needs a name}; shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
if ! [[ $minutes =~ ^[0-9]+$ ]] || ((minutes < 5)); then
    echo "--minutes must be a whole number >= 5 (the RSS windows after warm-up need it)" >&2
    exit 2
fi
total=$((minutes * 60))
need curl python3

work=$(mktemp -d /tmp/bimrl-soak.XXXXXX)
declare -A actor_pid=()
learner_pid=""
cleanup() {
    for p in "${actor_pid[@]}" $learner_pid; do
        kill -CONT "$p" 2>/dev/null || true
        kill -KILL "$p" 2>/dev/null || true
    done
    wait 2>/dev/null || true
    if [[ ${KEEP:-0} == 1 ]]; then say "kept $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT INT TERM

tiny_config "$work/config.toml" "$variant" 8
port=$(free_port)
mport=$(free_port)
run=$work/run
start_learner() {  # start_learner [--resume]
    MALLOC_MMAP_THRESHOLD_=131072 "$bin/learner" --port "$port" --metrics-port "$mport" --config "$work/config.toml" \
        --run-dir "$run" --checkpoint-every 20 "$@" >>"$work/learner.log" 2>&1 &
    learner_pid=$!
}
metrics() { scrape "$mport"; }
metric() { metrics | pick "$1"; }
start_actor() {  # start_actor K
    "$bin/actor" --learner-addr "http://127.0.0.1:$port" --num-envs 4 \
        --actor-id "soak-$1" >>"$work/actor-$1.log" 2>&1 &
    actor_pid[$1]=$!
}

start_learner
metrics_up() { [[ -n $(metric bimrl_frames_total) ]]; }
wait_until 60 "learner metrics" metrics_up >/dev/null
for k in 1 2 3; do start_actor "$k"; done
three() { [[ $(metric bimrl_actors_connected) == 3 ]]; }
wait_until 90 "3 actors connected" three >/dev/null
say "learner pid $learner_pid, 3 actors, ${minutes} min; work dir $work"

series=${csv:-$work/series.csv}
echo "t_s,learner_pid,rss_kb,fds,frames_total,policy_version,actors_connected" >"$series"
restart_at=$((total * 2 / 5))
((minutes < 10)) && restart_at=60
restarted_at=""
kills=0
stops=0
next_kill=45
next_sample=0
next_stop=60
stopped_actor=""
stop_until=0
last_version=0
restart_version=0
t0=$(date +%s)
while true; do
    now=$(($(date +%s) - t0))
    ((now >= total)) && break
    # RSS and descriptors every second, the metrics every 10 s. The floor
    # needs samples between updates: at one sample per 10 s a 45 s window
    # holds 4-5, and on a busy machine (an update taking most of 10 s) all of
    # them can fall inside updates, which reads as growth.
    rss=$(awk '/^VmRSS/ { print $2 }' "/proc/$learner_pid/status" 2>/dev/null || echo "")
    fds=$(find "/proc/$learner_pid/fd" -mindepth 1 -maxdepth 1 2>/dev/null | wc -l)
    if ((now >= next_sample)); then
        next_sample=$((now + 10))
        m=$(metrics)
        v=$(pick bimrl_policy_version <<<"$m")
        echo "$now,$learner_pid,$rss,$fds,$(pick bimrl_frames_total <<<"$m"),$v,$(pick bimrl_actors_connected <<<"$m")" >>"$series"
        if [[ -n $v ]]; then
            ((v >= last_version)) || fail "policy version went down: $last_version -> $v"
            last_version=$v
        fi
    else
        echo "$now,$learner_pid,$rss,$fds,,," >>"$series"
    fi
    # An actor SIGKILLed and restarted every ~45 s (not the stopped one).
    if ((now >= next_kill)); then
        k=$((kills % 3 + 1))
        [[ $k == "$stopped_actor" ]] && k=$(((k % 3) + 1))
        kill -KILL "${actor_pid[$k]}" 2>/dev/null || true
        wait "${actor_pid[$k]}" 2>/dev/null || true
        start_actor "$k"
        kills=$((kills + 1))
        next_kill=$((now + 45))
    fi
    # One actor SIGSTOPped for 60 s every ~5 min.
    if [[ -z $stopped_actor ]] && ((now >= next_stop && now + 60 < total)); then
        stopped_actor=$(((stops % 3) + 1))
        kill -STOP "${actor_pid[$stopped_actor]}"
        stop_until=$((now + 60))
        stops=$((stops + 1))
        next_stop=$((now + 300))
        say "actor $stopped_actor stopped for 60 s"
    fi
    if [[ -n $stopped_actor ]] && ((now >= stop_until)); then
        kill -CONT "${actor_pid[$stopped_actor]}" 2>/dev/null || true
        stopped_actor=""
    fi
    # The learner SIGTERMed (final checkpoint) and resumed, once.
    if [[ -z $restarted_at ]] && ((now >= restart_at)); then
        restart_version=$(metric bimrl_policy_version)
        say "SIGTERM to the learner at version ${restart_version:-?}"
        kill -TERM "$learner_pid"
        wait "$learner_pid" || fail "the learner exited $? after SIGTERM"
        grep -q "checkpoint written" "$work/learner.log" || fail "no checkpoint written at SIGTERM"
        start_learner --resume
        wait_until 90 "resumed learner metrics" metrics_up >/dev/null
        v=$(metric bimrl_policy_version)
        ((v >= restart_version)) || fail "resumed at version $v < $restart_version"
        restarted_at=$(($(date +%s) - t0))
        say "resumed at version $v (pid $learner_pid) after $((restarted_at - now)) s"
    fi
    sleep 1
done
if [[ -n $stopped_actor ]]; then kill -CONT "${actor_pid[$stopped_actor]}" 2>/dev/null || true; fi

# Frame accounting with no task in flight: actors stopped, learner idle.
for k in 1 2 3; do kill -TERM "${actor_pid[$k]}" 2>/dev/null || true; done
for k in 1 2 3; do wait "${actor_pid[$k]}" 2>/dev/null || true; done
actor_pid=()
prev=-1
for _ in $(seq 1 30); do
    f=$(metric bimrl_frames_total)
    [[ $f == "$prev" ]] && break
    prev=$f
    sleep 2
done
# One scrape for both, so they describe the same update (one may be under
# way: the rows of later updates are left out of the comparison).
final_scrape=$(metrics)
frames_total=$(pick bimrl_frames_total <<<"$final_scrape")
updates_total=$(pick bimrl_policy_version <<<"$final_scrape")
kill -TERM "$learner_pid"
wait "$learner_pid" || fail "the learner exited $? at the end"
learner_pid=""
grep -l "panicked" "$work"/*.log && fail "a panic in the logs above"

set +e
python3 - "$series" "$run/tasks.csv" "$run/metrics.csv" "$frames_total" "$restarted_at" "$total" \
    "$kills" "$stops" "$updates_total" <<'PY'
import csv, sys
series, ledger, metrics, frames_total, restarted, total, kills, stops, version = sys.argv[1:]
frames_total, restarted, total = int(frames_total), int(restarted), int(total)
rows = [r for r in csv.DictReader(open(series)) if r["rss_kb"]]
after = [r for r in rows if int(r["t_s"]) >= restarted]
life = total - restarted
warm = restarted + max(life // 4, 120)
win = max(0.15 * total, 30)
base = [r for r in after if warm <= int(r["t_s"]) < warm + win]
last = [r for r in after if int(r["t_s"]) >= max(total - win, warm + win)]
if not base or not last:
    sys.exit(f"too few samples: {len(base)} after warm-up, {len(last)} at the end")
rss0 = min(int(r["rss_kb"]) for r in base)
rss1 = min(int(r["rss_kb"]) for r in last)
peak0 = max(int(r["rss_kb"]) for r in base)
peak1 = max(int(r["rss_kb"]) for r in last)
fd0 = max(int(r["fds"]) for r in base)
fd1 = max(int(r["fds"]) for r in last)
growth = rss1 / rss0 - 1
all_tasks = list(csv.DictReader(open(ledger)))
keys = [(t["actor_id"], t["incarnation"], t["sequence"]) for t in all_tasks]
dupes = len(keys) - len(set(keys))
# The scrape saw `version` updates (policy version = updates done).
tasks = [t for t in all_tasks if int(t["updates"]) <= int(version)]
ledger_frames = sum(int(t["frames"]) for t in tasks)
m = [r for r in csv.DictReader(open(metrics)) if int(r["updates"]) == int(version)]
csv_frames = int(m[-1]["frames"]) if m else -1
checks = [
    ("RSS floor growth after warm-up", f"{rss0/1024:.0f} -> {rss1/1024:.0f} MiB ({growth*100:+.1f}%; peaks {peak0/1024:.0f}, {peak1/1024:.0f})", "< +5%", growth < 0.05),
    ("open descriptors", f"max {fd0} -> max {fd1}", "<= +3", fd1 <= fd0 + 3),
    ("frames: metric vs tasks.csv", f"{frames_total} vs {ledger_frames} ({len(tasks)} tasks)", "equal", frames_total == ledger_frames),
    (f"frames: metrics.csv at update {version}", f"{csv_frames}", "equal", csv_frames == frames_total),
    ("tasks trained twice", f"{dupes}", "0", dupes == 0),
]
print()
print(f"soak: {total // 60} min, {kills} actor kills, {stops} actor stops of 60 s, 1 learner restart; final version {version}")
print(f"{'check':<38} {'measured':<44} {'pass if':<8} result")
for name, got, want, ok in checks:
    print(f"{name:<38} {got:<44} {want:<8} {'ok' if ok else 'FAIL'}")
sys.exit(0 if all(c[3] for c in checks) else 1)
PY
status=$?
set -e
[[ -n $csv ]] && say "series in $csv"
((status == 0)) || fail "a check failed (table above)"
say "PASS"
