#!/usr/bin/env bash
# Regenerates the committed golden fixtures from the real Python package
# (exact commands; takes about a minute). Needs the reference dump tools:
# $BIMRL_REF_TOOLS, default ../shared/tools next to the clone.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
bash scripts/setup.sh
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
tools=${BIMRL_REF_TOOLS:-$BIMRL_ROOT/../shared/tools}
py=$BIMRL_REF_VENV/bin/python
out=minigrid/tests/fixtures
envs=$("$CARGO_TARGET_DIR/debug/minigrid" list 2>/dev/null | awk '{print $1}' | grep -v SpecZoo | paste -sd, ||
    cargo run --quiet -p minigrid --bin minigrid -- list | awk '{print $1}' | grep -v SpecZoo | paste -sd,)
"$py" "$tools/minigrid_ref_dump.py" --out "$out/minigrid/random" --seeds 0-19 --steps 200 \
    --envs "$envs,SpecZoo-9x9" --zoo-seeds 0-199
"$py" "$tools/minigrid_ref_dump.py" --policy planner --noise-pct 10 --out "$out/minigrid/planner" \
    --seeds 0-9 --steps 300 --envs "$envs"
"$py" "$tools/np_rng_vectors.py" | gzip -9n > "$out/np_rng_vectors.txt.gz"
