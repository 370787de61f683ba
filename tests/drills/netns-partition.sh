#!/usr/bin/env bash
# Drill (issue 14.5): a bad network, then a real partition, between a learner
# and an actor that run inside a network namespace this script creates, on
# that namespace's own loopback (127.0.0.1; nothing else is reachable from it).
#
#   1. baseline: SHAPE_S seconds of training on a clean loopback;
#   2. bad network: delay 100 ms ± 20 ms and 2% loss for SHAPE_S seconds;
#      training must keep going (frames/s and versions measured);
#   3. partition: a firewall rule inside the namespace DROPS (not rejects)
#      every packet to the learner's port for CUT_S seconds: the learner must
#      notice (bimrl_actors_connected -> 0) and the actor must notice (its
#      "learner session failed" log line) within NOTICE_S (30) seconds;
#   4. the rule is removed: training must recover (the actor reconnected,
#      frames rising again) within RECOVER_S (60) seconds.
#
# tc netem where the kernel has it. This VM's kernel has no qdisc modules at
# all ("Specified qdisc kind is unknown", even for prio), so there the loss is
# an nftables rule dropping 2% of TCP packets at random (numgen) and the
# delay a userspace relay in the namespace (delay_relay.py: each direction's
# chunks delayed by 100 ± 20 ms, order kept, only while shaping; the clean
# baseline takes the same path undelayed) that the actor dials; the script
# says which it used. A namespace that cannot be made fails the drill.
#
# Usage: tests/drills/netns-partition.sh [--quick]
#   --quick: SHAPE_S=25 CUT_S=35 (the test command's version, ~2.5 min);
#   default SHAPE_S=60 CUT_S=60 (~5 min). Environment overrides: SHAPE_S,
#   CUT_S, NOTICE_S, RECOVER_S, CSV (write the 1 s samples there).
# Needs root (ip netns), iproute2, nftables, curl, python3, and the release
# binaries (built here if missing).
set -euo pipefail
DRILL=partition
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
source "$here/lib.sh"

quick=0
[[ ${1:-} == --quick ]] && quick=1
shape_s=${SHAPE_S:-$((quick ? 25 : 60))}
cut_s=${CUT_S:-$((quick ? 35 : 60))}
notice_s=${NOTICE_S:-30}
recover_s=${RECOVER_S:-60}
[[ $(id -u) == 0 ]] || fail "needs root to create a network namespace"
need ip nft curl python3

ns=bimrl-part-$$
work=$(mktemp -d /tmp/bimrl-partition.XXXXXX)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    # Whatever still runs in the namespace (the background pids above are
    # those of the shells that started them): deleting a namespace kills
    # nothing, and a leftover learner would eat a core for hours.
    ip netns pids "$ns" 2>/dev/null | xargs -r kill -KILL 2>/dev/null || true
    wait 2>/dev/null || true
    ip netns del "$ns" 2>/dev/null || true
    if [[ ${KEEP:-0} == 1 ]]; then say "kept $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT INT TERM
ip netns add "$ns" || fail "cannot create network namespace $ns (ip netns add)"
in_ns() { ip netns exec "$ns" "$@"; }
in_ns ip link set lo up || fail "cannot bring up lo in $ns"
[[ $(in_ns ip -o addr show dev lo) == *127.0.0.1* ]] || fail "no 127.0.0.1 in $ns"

port=50051
mport=9100
relay_port=50052
tiny_config "$work/config.toml" rl2 4
ip netns exec "$ns" "$bin/learner" --port "$port" --metrics-port "$mport" --config "$work/config.toml" \
    --run-dir "$work/run" --checkpoint-every 0 >"$work/learner.log" 2>&1 &
pids+=("$!")

metric() { { in_ns curl -fsS --max-time 2 "http://127.0.0.1:$mport/metrics" 2>/dev/null || true; } | pick "$1"; }
up() { [[ -n $(metric bimrl_frames_total) ]]; }
wait_until 60 "learner metrics up" up >/dev/null

# Shaping: netem if the kernel has it, else nft loss + the delay relay.
if in_ns tc qdisc add dev lo root netem delay 100ms 20ms loss 2% 2>/dev/null; then
    # It works: off again until the bad-network phase.
    in_ns tc qdisc del dev lo root
    shaping="tc netem delay 100ms 20ms loss 2% on lo"
    shape_on() { in_ns tc qdisc add dev lo root netem delay 100ms 20ms loss 2%; }
    shape_off() { in_ns tc qdisc del dev lo root 2>/dev/null || true; }
    actor_port=$port
else
    shaping="nftables 2% random TCP drop + delay_relay.py 100±20 ms per direction (no netem qdisc in this kernel)"
    ip netns exec "$ns" python3 "$here/delay_relay.py" "$relay_port" "$port" 100 20 >"$work/relay.log" 2>&1 &
    relay_pid=$!
    pids+=("$relay_pid")
    relay_up() { in_ns bash -c "exec 3<>/dev/tcp/127.0.0.1/$relay_port" 2>/dev/null; }
    wait_until 10 "delay relay up" relay_up >/dev/null
    # The relay passes bytes through undelayed until SIGUSR1, so the clean
    # baseline takes the same path.
    shape_on() {
        kill -USR1 "$relay_pid"
        in_ns nft -f - <<EOF
table inet bimrl_shape {
    chain input {
        type filter hook input priority 0; policy accept;
        meta l4proto tcp numgen random mod 100 < 2 drop
    }
}
EOF
    }
    shape_off() {
        kill -USR2 "$relay_pid"
        in_ns nft delete table inet bimrl_shape 2>/dev/null || true
    }
    actor_port=$relay_port
fi
say "shaping: $shaping"

ip netns exec "$ns" "$bin/actor" --learner-addr "http://127.0.0.1:$actor_port" --num-envs 4 \
    --actor-id partition-drill --seed 7 >"$work/actor.log" 2>&1 &
pids+=("$!")
connected() { [[ $(metric bimrl_actors_connected) == 1 ]]; }
wait_until 60 "actor connected" connected >/dev/null
training() { (($(metric bimrl_frames_total) > 0)); }
wait_until 60 "first frames accepted" training >/dev/null

csv=${CSV:-$work/samples.csv}
echo "t_s,phase,frames_total,policy_version,actors_connected" >"$csv"
sample() {  # sample PHASE: one CSV row; prints frames
    local f v a
    f=$(metric bimrl_frames_total)
    v=$(metric bimrl_policy_version)
    a=$(metric bimrl_actors_connected)
    echo "$(($(date +%s) - started)),$1,${f:-},${v:-},${a:-}" >>"$csv"
    echo "${f:-0}"
}
phase() {  # phase NAME SECONDS: samples each second; prints "frames versions"
    local name=$1 secs=$2 f0 f1 v0 v1
    f0=$(sample "$name")
    v0=$(metric bimrl_policy_version)
    for _ in $(seq 1 "$secs"); do
        sleep 1
        f1=$(sample "$name")
    done
    v1=$(metric bimrl_policy_version)
    echo "$((f1 - f0)) $((${v1:-0} - ${v0:-0}))"
}

probe_ms() {  # connect + one HTTP/2 request to the actor's address: curl's total, in ms
    in_ns curl -s -o /dev/null --http2-prior-knowledge --max-time 10 -w '%{time_total}' \
        "http://127.0.0.1:$actor_port/" | awk '{ printf "%.0f", $1 * 1000 }'
}
clean_probe=$(probe_ms)
read -r base_frames base_versions < <(phase baseline "$shape_s")
say "baseline: $base_frames frames, $base_versions versions in ${shape_s}s"
shape_on
bad_probe=$(probe_ms)
read -r bad_frames bad_versions < <(phase shaped "$shape_s")
shape_off
say "bad network: $bad_frames frames, $bad_versions versions in ${shape_s}s"
((bad_frames > 0 && bad_versions > 0)) || fail "training stopped under delay and loss"

# The cut: drop (no RST, no ICMP) everything to the learner's port, and to
# the relay's, so no side hears from the other.
actor_warnings_before=$(grep -c "learner session failed" "$work/actor.log" || true)
in_ns nft -f - <<EOF
table inet bimrl_cut {
    chain input {
        type filter hook input priority -10; policy accept;
        tcp dport { $port, $relay_port } drop
    }
}
EOF
cut_at=$(date +%s)
learner_noticed=""
actor_noticed=""
frames_at_cut=$(sample cut)
while (($(date +%s) - cut_at < cut_s)); do
    sleep 1
    sample cut >/dev/null
    now=$(($(date +%s) - cut_at))
    if [[ -z $learner_noticed && $(metric bimrl_actors_connected) == 0 ]]; then
        learner_noticed=$now
        say "learner noticed the partition after ${now}s (bimrl_actors_connected = 0)"
    fi
    if [[ -z $actor_noticed ]] &&
        (($(grep -c "learner session failed" "$work/actor.log" || true) > actor_warnings_before)); then
        actor_noticed=$now
        say "actor noticed the partition after ${now}s: $(grep "learner session failed" "$work/actor.log" | tail -1 | sed 's/.*error=//' | head -c 120)"
    fi
done
frames_in_cut=$(($(sample cut) - frames_at_cut))
in_ns nft delete table inet bimrl_cut
say "rule removed after ${cut_s}s; bimrl_frames_total rose by ${frames_in_cut} during the cut (tasks received before it)"
[[ -n $learner_noticed ]] || fail "the learner never noticed the partition in ${cut_s}s"
[[ -n $actor_noticed ]] || fail "the actor never noticed the partition in ${cut_s}s"
((learner_noticed <= notice_s)) || fail "the learner noticed after ${learner_noticed}s (> ${notice_s}s)"
((actor_noticed <= notice_s)) || fail "the actor noticed after ${actor_noticed}s (> ${notice_s}s)"

f_heal=$(metric bimrl_frames_total)
recovered() {
    sample recovery >/dev/null
    [[ $(metric bimrl_actors_connected) == 1 ]] && (($(metric bimrl_frames_total) > f_heal))
}
recover_after=$(wait_until "$recover_s" "training recovered after the partition" recovered)
say "training recovered ${recover_after}s after the rule was removed"
read -r after_frames after_versions < <(phase after 10)
grep -q "panicked" "$work/learner.log" "$work/actor.log" && fail "a panic in the logs"

rate() { awk -v f="$1" -v s="$2" 'BEGIN { printf "%.0f", f / s }'; }
echo
printf '%-34s %s\n' "drill" "measured"
printf '%-34s %s\n' "shaping" "$shaping"
printf '%-34s %s ms clean, %s ms shaped\n' "HTTP/2 connect + request" "$clean_probe" "$bad_probe"
printf '%-34s %s frames/s, %s versions\n' "clean loopback (${shape_s}s)" "$(rate "$base_frames" "$shape_s")" "$base_versions"
printf '%-34s %s frames/s, %s versions\n' "100±20 ms, 2% loss (${shape_s}s)" "$(rate "$bad_frames" "$shape_s")" "$bad_versions"
printf '%-34s learner %ss, actor %ss (limit %ss)\n' "partition noticed" "$learner_noticed" "$actor_noticed" "$notice_s"
printf '%-34s %ss after healing (limit %ss)\n' "training recovered" "$recover_after" "$recover_s"
printf '%-34s %s frames/s, %s versions\n' "after healing (10s)" "$(rate "$after_frames" 10)" "$after_versions"
[[ -n ${CSV:-} ]] && say "samples in $csv"
left=$(ip netns pids "$ns" | wc -l)
say "PASS ($left processes left in $ns; the exit trap kills them)"
