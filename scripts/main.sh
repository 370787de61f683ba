#!/usr/bin/env bash
# The project's main job: a real local distributed BIMRL run on
# MiniGrid-MultiRoom-N4-S5-v1. Starts the learner (release build, gRPC on a
# free port, metrics on another), one actor connected to it, and shows the
# learner's one-line progress (frames, fps, version, episode-4 eval return).
# Ctrl-C stops both: the learner finishes its update and checkpoints into
# the run dir; rerunning resumes from there. Extra arguments go to the
# learner (e.g. --max-frames 200000, --variant rl2, --run-dir DIR).
# NUM_ENVS sets the actor's batch (default: the actor's, the config's sampler.num_envs).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"

bash scripts/setup.sh
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
cargo build --release --quiet -p learner -p actor
bin=$CARGO_TARGET_DIR/release
run_dir=runs/bimrl-MiniGrid-MultiRoom-N4-S5-v1
args=("$@")
own_run_dir=(--run-dir "$run_dir")
for ((i = 0; i < ${#args[@]}; i++)); do
    if [[ ${args[i]} == --run-dir ]]; then run_dir=${args[i + 1]}; own_run_dir=(); fi
done
mkdir -p "$run_dir"
rm -f "$run_dir/learner.addr"

"$bin/learner" --env MiniGrid-MultiRoom-N4-S5-v1 --port 0 --metrics-port 0 \
    "${own_run_dir[@]}" --resume "${args[@]}" 2>"$run_dir/learner.log" &
learner=$!
actor=""
cleanup() {
    trap - EXIT INT TERM
    [[ -n $actor ]] && kill -TERM "$actor" 2>/dev/null || true
    kill -TERM "$learner" 2>/dev/null || true
    wait 2>/dev/null || true
}
trap cleanup EXIT INT TERM

for _ in $(seq 1 240); do
    [[ -s $run_dir/learner.addr ]] && break
    kill -0 "$learner" 2>/dev/null || { cat "$run_dir/learner.log" >&2; exit 1; }
    sleep 0.25
done
port=$(sed 's/.*://' "$run_dir/learner.addr")
"$bin/actor" --learner-addr "http://127.0.0.1:$port" ${NUM_ENVS:+--num-envs "$NUM_ENVS"} \
    2>"$run_dir/actor.log" &
actor=$!
echo "[main] learner on port $port, metrics on port $(sed 's/.*://' "$run_dir/metrics.addr"), logs in $run_dir/{learner,actor}.log"
wait "$learner"
