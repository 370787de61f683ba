# shellcheck shell=bash
# Shared by the drills (soak.sh, netns-partition.sh, storm.sh): sourced
# right after `set -euo pipefail`, with DRILL set to the drill's name. Enters
# the repository root and defines:
#   say MSG / fail MSG     progress lines "[drill  Ns] ..."; fail exits 1
#                          (to stderr, so it shows from inside $(...) too)
#   need TOOL...           fail unless each tool is installed
#   bin                    the release binaries' dir (built when missing)
#   free_port              an unused 127.0.0.1 port
#   tiny_config FILE VARIANT TASKS_PER_UPDATE
#                          a learner config that updates every few seconds
#                          on 2 cores (MiniGrid-Empty-5x5-v0, 4 envs per
#                          actor, no evaluation to speak of, endless budget)
#   scrape PORT            the Prometheus text of 127.0.0.1:PORT/metrics
#                          (empty when it does not answer within 2 s)
#   pick NAME              the first sample of metric NAME in the Prometheus
#                          text on stdin, as an integer
#   wait_until SECS WHAT CMD...
#                          polls CMD every 0.5 s; prints the seconds it took,
#                          fails naming WHAT after SECS

# shellcheck source=../../scripts/env.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/env.sh"
cd "$BIMRL_ROOT" || exit 1

started=$(date +%s)
say() { printf '[%s %4ds] %s\n' "$DRILL" "$(($(date +%s) - started))" "$*"; }
fail() {
    say "FAIL: $*" >&2
    exit 1
}
need() {
    local tool
    for tool; do
        command -v "$tool" >/dev/null || fail "$tool is missing"
    done
}

if [[ ! -x $CARGO_TARGET_DIR/release/learner || ! -x $CARGO_TARGET_DIR/release/actor ]]; then
    cargo build --release --quiet -p learner -p actor
fi
# shellcheck disable=SC2034 # used by the drills that source this
bin=$CARGO_TARGET_DIR/release

free_port() {
    python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

tiny_config() {
    cat >"$1" <<EOF
[run]
variant = "$2"
env_id = "MiniGrid-Empty-5x5-v0"
total_frames = 1_000_000_000
[sampler]
num_envs = 4
tasks_per_update = $3
update_budget = "tasks"
[ppo]
epochs = 1
minibatches = 1
[eval]
every_updates = 1_000_000
tasks = 1
EOF
}

scrape() { curl -fsS --max-time 2 "http://127.0.0.1:$1/metrics" 2>/dev/null || true; }
pick() { awk -v m="$1" '$1 == m && !seen { printf "%d\n", $2; seen = 1 }'; }

wait_until() {
    local limit=$1 what=$2 t0
    shift 2
    t0=$(date +%s)
    until "$@"; do
        (($(date +%s) - t0 < limit)) || fail "$what: not within ${limit}s"
        sleep 0.5
    done
    echo $(($(date +%s) - t0))
}
