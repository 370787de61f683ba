#!/usr/bin/env bash
# Side-by-side MiniGrid speed: the Python reference (bench() of
# tools/minigrid_speed.py, gym.make'd env, random actions, resets in the loop)
# and `minigrid bench` (one core, same protocol), in one run, with the ratio.
# Usage: scripts/bench-minigrid.sh [SECONDS] [TRIALS] [ENV_ID ...]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
secs=${1:-2}
trials=${2:-3}
shift $(( $# > 2 ? 2 : $# ))
envs=("$@")
[[ ${#envs[@]} -gt 0 ]] || envs=(MiniGrid-MultiRoom-N4-S5-v1 MiniGrid-MultiRoom-N6-v0
    MiniGrid-KeyCorridorS3R1-v0 MiniGrid-KeyCorridorS3R2-v0 MiniGrid-Empty-5x5-v0 MiniGrid-DoorKey-5x5-v0)
bash scripts/setup.sh >/dev/null
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
cargo build --release --quiet -p minigrid --bin minigrid
bin=$CARGO_TARGET_DIR/release/minigrid
printf '%-30s %14s %14s %9s\n' env "python steps/s" "rust steps/s" ratio
for id in "${envs[@]}"; do
    py=$(PYTHONPATH=$BIMRL_ROOT/tools "$BIMRL_REF_VENV/bin/python" -W ignore -c "
import sys, gymnasium as gym, minigrid, minigrid_speed
env = gym.make(sys.argv[1])
print(round(max(minigrid_speed.bench(env, float(sys.argv[2])) for _ in range(int(sys.argv[3])))))
" "$id" "$secs" "$trials")
    rs=0
    for _ in $(seq "$trials"); do
        v=$("$bin" bench --env "$id" --seconds "$secs" | sed 's/.*"steps_per_sec":\([0-9]*\).*/\1/')
        (( v > rs )) && rs=$v
    done
    printf '%-30s %14d %14d %8.0fx\n' "$id" "$py" "$rs" "$(echo "$rs / $py" | bc -l)"
done
echo "(best of $trials trials of ${secs}s each, one process per side, $(nproc --all) cores on this machine)"
