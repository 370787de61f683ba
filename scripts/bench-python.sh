#!/usr/bin/env bash
# Steps/s of the engine's Python package against Farama's minigrid in one run:
# single env (through gymnasium.make, and bare) and bimrl_minigrid.VectorEnv
# against gymnasium.vector.SyncVectorEnv (python/benches/bench.py).
# Usage: scripts/bench-python.sh [--seconds 2] [--trials 3] [--num-envs 64] [--envs ID,ID]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"
bash scripts/setup.sh >/dev/null
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
exec "$BIMRL_PY_VENV/bin/python" python/benches/bench.py "$@"
