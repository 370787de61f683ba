#!/usr/bin/env bash
# Drill (issue 14.4): storms on one machine, all on 127.0.0.1.
#
#   1. one actor trains for a while: the learner's RSS with 1 actor;
#   2. ACTORS (32) more actors start at once (1 env each): the learner admits
#      up to --max-actors (MAX_ACTORS, 24, counting the first) and refuses the
#      rest with RESOURCE_EXHAUSTED ("--max-actors"; they back off and retry);
#      pass: exactly MAX_ACTORS connected, refusals counted, every admitted
#      actor has tasks trained within ADMIT_S (120) seconds (tasks.csv), and
#      the learner's RSS stays within RSS_SLACK_MB (300) of the 1-actor figure
#      (memory follows the queue, not the crowd);
#   3. back to one actor; IDLE (1000) TCP connections that send nothing are
#      opened and held, and UNAUTH (200) gRPC calls without the token are made
#      meanwhile: training must go on (frames rising), every idle connection
#      must be closed by the learner (first-byte timeout, 10 s) and every
#      unauthenticated call answered UNAUTHENTICATED (grpc-status 16).
#
# Usage: tests/drills/storm.sh [--quick]   (--quick: ACTORS=12 MAX_ACTORS=8
#   IDLE=300 UNAUTH=50, the test command's version). Prints a table; exits
#   non-zero when a check fails.
set -euo pipefail
DRILL=storm
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

quick=0
[[ ${1:-} == --quick ]] && quick=1
actors=${ACTORS:-$((quick ? 12 : 32))}
max_actors=${MAX_ACTORS:-$((quick ? 8 : 24))}
idle=${IDLE:-$((quick ? 300 : 1000))}
unauth=${UNAUTH:-$((quick ? 50 : 200))}
admit_s=${ADMIT_S:-120}
rss_slack_mb=${RSS_SLACK_MB:-300}
need curl python3
((actors >= max_actors)) || fail "ACTORS ($actors) must be at least MAX_ACTORS ($max_actors)"
work=$(mktemp -d /tmp/bimrl-storm.XXXXXX)
pids=()
learner_pid=""
cleanup() {
    for p in "${pids[@]}" $learner_pid; do kill -KILL "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    if [[ ${KEEP:-0} == 1 ]]; then say "kept $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT INT TERM

tiny_config "$work/config.toml" rl2 8
port=$(free_port)
mport=$(free_port)
export BIMRL_AUTH_TOKEN
BIMRL_AUTH_TOKEN=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
"$bin/learner" --port "$port" --metrics-port "$mport" --config "$work/config.toml" \
    --run-dir "$work/run" --checkpoint-every 0 --max-actors "$max_actors" >"$work/learner.log" 2>&1 &
learner_pid=$!
metric() { scrape "$mport" | pick "$1"; }
rss_mb() { awk '/^VmRSS/ { printf "%d", $2 / 1024 }' "/proc/$learner_pid/status"; }
start_actor() {  # start_actor ID
    "$bin/actor" --learner-addr "http://127.0.0.1:$port" --num-envs 1 \
        --actor-id "$1" >"$work/$1.log" 2>&1 &
    pids+=("$!")
}
up() { [[ -n $(metric bimrl_frames_total) ]]; }
wait_until 60 "learner metrics" up >/dev/null
start_actor first
frames_positive() { (($(metric bimrl_frames_total) > 0)); }
wait_until 90 "first actor training" frames_positive >/dev/null
sleep 20
rss_one=$(rss_mb)
say "1 actor: learner RSS ${rss_one} MiB"

# --- a crowd at once --------------------------------------------------------
for k in $(seq 1 "$actors"); do start_actor "crowd-$k"; done
crowd_t0=$(date +%s)
say "$actors actors started at once (limit --max-actors $max_actors)"
full() { [[ $(metric bimrl_actors_connected) == "$max_actors" ]]; }
t_full=$(wait_until "$admit_s" "$max_actors actors connected" full)
refused_by_log() { grep -l -- "--max-actors" "$work"/crowd-*.log 2>/dev/null | wc -l; }
enough_refused() { (($(refused_by_log) >= actors + 1 - max_actors)); }
wait_until 60 "refusals in the refused actors' logs" enough_refused >/dev/null
# Every admitted actor gets tasks trained within the bound.
fed() {
    python3 - "$work/run/tasks.csv" "$max_actors" <<'PY'
import csv, sys
ids = {r["actor_id"] for r in csv.DictReader(open(sys.argv[1]))}
sys.exit(0 if len(ids) >= int(sys.argv[2]) else 1)
PY
}
remaining=$((admit_s - ($(date +%s) - crowd_t0)))
((remaining > 0)) || remaining=1
t_fed=$(wait_until "$remaining" "tasks trained from every admitted actor" fed)
t_fed=$(($(date +%s) - crowd_t0))
connected=$(metric bimrl_actors_connected)
sleep 10
rss_crowd=$(rss_mb)
refused_total=$(metric bimrl_actors_refused_total)
fed_ids=$(python3 -c 'import csv,sys; print(len({r["actor_id"] for r in csv.DictReader(open(sys.argv[1]))}))' "$work/run/tasks.csv")
say "crowd: $connected connected after ${t_full}s, $fed_ids actors with trained tasks after ${t_fed}s, $refused_total refusals, RSS ${rss_crowd} MiB"
((connected == max_actors)) || fail "$connected actors connected, want $max_actors"
((refused_total >= actors + 1 - max_actors)) || fail "only $refused_total refusals"
((rss_crowd <= rss_one + rss_slack_mb)) || fail "RSS grew from $rss_one to $rss_crowd MiB with the crowd"
# Back to the first actor alone.
for p in "${pids[@]:1}"; do kill -TERM "$p" 2>/dev/null || true; done
for p in "${pids[@]:1}"; do wait "$p" 2>/dev/null || true; done
pids=("${pids[0]}")
alone() { [[ $(metric bimrl_actors_connected) == 1 ]]; }
wait_until 60 "back to one actor" alone >/dev/null

# --- idle and unauthenticated connections ------------------------------------
f0=$(metric bimrl_frames_total)
python3 - "$port" "$idle" "$work/idle.out" <<'PY' &
import select, socket, sys, time
port, n, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
socks, failed = [], 0
for _ in range(n):
    s = socket.socket()
    s.settimeout(5)
    try:
        s.connect(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)
    except OSError:
        failed += 1
t0 = time.monotonic()
closed = {}
while time.monotonic() - t0 < 25 and len(closed) < len(socks):
    r, _, _ = select.select([s for s in socks if s.fileno() not in closed], [], [], 1.0)
    for s in r:
        try:
            data = s.recv(4096)
        except OSError:
            data = b""
        if not data:
            closed[s.fileno()] = time.monotonic() - t0
times = sorted(closed.values())
with open(out, "w") as f:
    f.write(f"{len(socks)} {failed} {len(closed)} {times[0] if times else -1:.1f} {times[-1] if times else -1:.1f}\n")
PY
idle_pid=$!
pids+=("$idle_pid")
sleep 2
unauth_ok=0
for _ in $(seq 1 "$unauth"); do
    code=$(curl -s --max-time 5 --http2-prior-knowledge -o /dev/null -D - \
        -H 'content-type: application/grpc' -H 'te: trailers' --data-binary '' \
        "http://127.0.0.1:$port/rl.v1.ActorLearner/Handshake" | tr -d '\r' |
        awk -F': ' 'tolower($1) == "grpc-status" { print $2 }')
    [[ $code == 16 ]] && unauth_ok=$((unauth_ok + 1))
done
wait "$idle_pid" || fail "the idle-connection holder failed"
read -r held connect_failed closed first_close last_close <"$work/idle.out"
sleep 3
f1=$(metric bimrl_frames_total)
say "idle: $held held ($connect_failed failed to connect), $closed closed by the learner after ${first_close}-${last_close}s; unauthenticated: $unauth_ok/$unauth refused with grpc-status 16; frames $f0 -> $f1"
((connect_failed == 0)) || fail "$connect_failed idle connections could not connect"
((closed == held)) || fail "only $closed of $held idle connections were closed"
((unauth_ok == unauth)) || fail "$((unauth - unauth_ok)) unauthenticated calls were not refused UNAUTHENTICATED"
((f1 > f0)) || fail "training stopped during the idle/unauthenticated storm"
grep -q panicked "$work"/*.log && fail "a panic in the logs"

echo
printf '%-44s %s\n' "check" "measured"
printf '%-44s %s\n' "$actors actors at once, --max-actors $max_actors" "$connected admitted after ${t_full}s, $refused_total refusals (RESOURCE_EXHAUSTED)"
printf '%-44s %s\n' "every admitted actor trained on" "$fed_ids actors within ${t_fed}s (bound ${admit_s}s)"
printf '%-44s %s\n' "learner RSS, 1 actor -> crowd" "$rss_one -> $rss_crowd MiB (bound +${rss_slack_mb})"
printf '%-44s %s\n' "$idle idle connections" "all closed by the learner after ${first_close}-${last_close}s"
printf '%-44s %s\n' "$unauth unauthenticated calls" "$unauth_ok UNAUTHENTICATED"
printf '%-44s %s\n' "training during the idle storm" "frames $f0 -> $f1"
say "PASS"
