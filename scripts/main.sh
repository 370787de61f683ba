#!/usr/bin/env bash
# The project's main job. Until the learner exists it runs the MiniGrid demo:
# meta-RL tasks (4 episodes on one layout) of MultiRoom-N4-S5-v1 played by a
# random policy on the native engine, with progress output and a picture of
# the layout. Extra arguments go to `minigrid demo`.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"

bash scripts/setup.sh
cargo build --release --quiet -p common --bin minigrid
mkdir -p runs/demo
"$CARGO_TARGET_DIR/release/minigrid" demo --env MiniGrid-MultiRoom-N4-S5-v1 \
    --render runs/demo/multiroom-n4-s5-v1-seed0.png "$@"
