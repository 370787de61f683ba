#!/usr/bin/env bash
# Regenerates the committed golden fixtures from the real Python package
# (exact commands; takes about a minute) with the project's own tools:
# tools/minigrid_dump.py and tools/np_rng_vectors.py, run by the reference venv
# that scripts/setup.sh installs.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
bash scripts/setup.sh
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
py=$BIMRL_REF_VENV/bin/python
out=minigrid/tests/fixtures
cargo build --quiet -p minigrid --bin minigrid
envs=$("$CARGO_TARGET_DIR/debug/minigrid" list | awk '{print $1}' | grep -v SpecZoo | paste -sd,)
"$py" tools/minigrid_dump.py --out "$out/minigrid/random" --seeds 0-19 --steps 200 \
    --envs "$envs,SpecZoo-9x9" --zoo-seeds 0-199
"$py" tools/minigrid_dump.py --policy planner --noise-pct 10 --out "$out/minigrid/planner" \
    --seeds 0-9 --steps 300 --envs "$envs"
"$py" tools/np_rng_vectors.py | gzip -9n > "$out/np_rng_vectors.txt.gz"
