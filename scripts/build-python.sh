#!/usr/bin/env bash
# Builds the engine's Python package (python/: crate bimrl-minigrid-py, module
# bimrl_minigrid) into a wheel with maturin and installs it into the project's
# Python venv ($BIMRL_PY_VENV, made by scripts/setup.sh). Idempotent: when the
# installed package was built from the current sources (a hash of python/,
# minigrid/ and the Cargo manifests, kept beside the venv) it only says so.
# Usage: scripts/build-python.sh [--force]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"

say() { printf '[python] %s\n' "$*"; }
py=$BIMRL_PY_VENV/bin/python
[[ -x $BIMRL_PY_VENV/bin/maturin ]] || { echo "[python] no maturin in $BIMRL_PY_VENV: run scripts/setup.sh" >&2; exit 1; }

sources_hash() {
    find python minigrid/src minigrid/Cargo.toml Cargo.toml Cargo.lock -type f \
        -not -path '*/__pycache__/*' -not -path '*/.pytest_cache/*' -print0 |
        sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1
}

stamp=$BIMRL_PY_VENV/.bimrl_minigrid-sources
want=$(sources_hash)
if [[ ${1:-} != --force && -f $stamp && $(cat "$stamp") == "$want" ]] &&
    "$py" -c 'import bimrl_minigrid' 2>/dev/null; then
    say "bimrl_minigrid is up to date in $BIMRL_PY_VENV"
    exit 0
fi
wheels=$CARGO_TARGET_DIR/wheels
# A fresh CARGO_TARGET_DIR (first build on a machine) does not exist yet.
mkdir -p "$wheels"
rm -f "$wheels"/bimrl_minigrid-*.whl
say "building the bimrl_minigrid wheel (maturin, release)"
"$BIMRL_PY_VENV/bin/maturin" build --release --manifest-path python/Cargo.toml \
    --interpreter "$py" --out "$wheels" >"$CARGO_TARGET_DIR/maturin.log" 2>&1 ||
    { tail -n 40 "$CARGO_TARGET_DIR/maturin.log" >&2; exit 1; }
wheel=$(ls "$wheels"/bimrl_minigrid-*.whl)
"$BIMRL_PY_VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps --force-reinstall "$wheel"
echo "$want" >"$stamp"
say "installed $(basename "$wheel") into $BIMRL_PY_VENV"
