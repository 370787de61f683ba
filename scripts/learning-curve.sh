#!/usr/bin/env bash
# Trains one variant in-process for a frame budget and leaves a metrics CSV
# and a PNG plot of held-out episode-1 and episode-4 return vs frames in the
# run dir. Usage: scripts/learning-curve.sh VARIANT ENV_ID FRAMES [RUN_DIR] [extra learner args]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
variant=${1:?variant}
env_id=${2:?env id}
frames=${3:?frames}
run_dir=${4:-runs/curve-$variant-$env_id-$frames}
shift $(( $# >= 4 ? 4 : $# ))
bash scripts/setup.sh >/dev/null
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
cargo build --release --quiet -p learner --bin learner
"$CARGO_TARGET_DIR/release/learner" --in-process --variant "$variant" --env "$env_id" \
    --max-frames "$frames" --run-dir "$run_dir" "$@"
echo "curve: $run_dir/metrics.csv and $run_dir/learning_curve.png"
