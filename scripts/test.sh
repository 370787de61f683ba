#!/usr/bin/env bash
# The project's test command: sets up what is missing (idempotent), then runs
# formatting and lint checks, every Rust test of the workspace, the engine
# crate's dependency boundary, a parity check of the MiniGrid engine against
# the Python reference on seeds that the committed fixtures never used (it
# never skips: if it cannot run, this command fails), the pytest suite of the
# engine's Python package (built and installed by setup.sh), the short
# versions of the reliability drills (tests/drills: soak, partition, storm), the offline
# Kubernetes manifest validation, and the docker-compose cluster test when a
# Docker engine is available.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"

bash scripts/setup.sh
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh

echo "[test] cargo fmt --check"
cargo fmt --all -- --check
echo "[test] cargo clippy (warnings are errors)"
cargo clippy --workspace --all-targets --quiet -- -D warnings
echo "[test] cargo test"
cargo test --workspace
echo "[test] the engine crate depends on nothing of ours, on neither tch nor tonic, and links no libtorch"
engine_deps=$(cargo tree -p minigrid --edges normal,build --prefix none | awk '{print $1}' | sort -u)
banned=$(grep -Ex 'common|actor|learner|integration-tests|tch|torch-sys|tonic.*|prost.*|rustls.*' <<<"$engine_deps" || true)
if [[ -n $banned ]]; then
    echo "[test] minigrid must not depend on: $(paste -sd' ' <<<"$banned")" >&2
    exit 1
fi
cargo build --quiet -p minigrid --bin minigrid
if ldd "$CARGO_TARGET_DIR/debug/minigrid" | grep -E 'libtorch|libc10|libssl|libcrypto'; then
    echo "[test] the minigrid binary links the libraries above" >&2
    exit 1
fi
echo "[test] MiniGrid parity on unseen seeds against the Python reference"
bash scripts/check-minigrid-parity.sh --seeds 1000-1005 --steps 120
echo "[test] the Python package bimrl_minigrid: links no libtorch; pytest (parity with minigrid, Gymnasium checker, errors)"
native=$("$BIMRL_PY_VENV/bin/python" -c 'import bimrl_minigrid._native as m; print(m.__file__)')
if ldd "$native" | grep -E 'libtorch|libc10'; then
    echo "[test] $native links the libraries above" >&2
    exit 1
fi
"$BIMRL_PY_VENV/bin/python" -m pytest -q -p no:cacheprovider python/tests
echo "[test] reliability drills (tests/drills): a soak with actor churn and a learner restart (5 min), a bad network and a partition in a network namespace, actor and connection storms"
cargo build --release --quiet -p learner -p actor
bash tests/drills/soak.sh --minutes 5
bash tests/drills/netns-partition.sh --quick
bash tests/drills/storm.sh --quick
echo "[test] Kubernetes manifests: render both overlays and validate against the API schemas"
bash deploy/k8s/validate.sh
echo "[test] docker-compose cluster (skipped without a Docker engine)"
if docker info >/dev/null 2>&1; then
    cargo build --release --quiet -p learner -p actor
fi
bash deploy/test-compose.sh
echo "[test] all checks passed"
