#!/usr/bin/env bash
# Installs everything the build and the tests need, idempotently (a second
# run only checks): PyTorch 2.15.0 from PyPI into a project-local venv (its
# libtorch is what tch links), the pinned reference MiniGrid venv used to
# generate and cross-check golden fixtures, and the Python venv where the
# engine's package bimrl_minigrid is built (maturin), installed and tested
# against the same pinned minigrid (scripts/build-python.sh). protoc, when needed, comes from a
# crate that vendors it, so there is nothing to install for it here.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"

say() { printf '[setup] %s\n' "$*"; }

command -v cargo >/dev/null || { echo "[setup] cargo not found: install Rust (rustup) first" >&2; exit 1; }
command -v python3 >/dev/null || { echo "[setup] python3 not found" >&2; exit 1; }

torch_ok() {
    local v
    v=$(sed -n "s/^__version__ = '\([^'+]*\).*/\1/p" "$LIBTORCH/version.py" 2>/dev/null || true)
    [[ $v == "$BIMRL_TORCH_VERSION" && -f $LIBTORCH/lib/libtorch_cpu.so ]]
}

if torch_ok; then
    say "libtorch $BIMRL_TORCH_VERSION ready in $BIMRL_TORCH_VENV"
else
    say "installing torch==$BIMRL_TORCH_VERSION from PyPI into $BIMRL_TORCH_VENV (about 3 GB, a few minutes)"
    python3 -m venv "$BIMRL_TORCH_VENV"
    "$BIMRL_TORCH_VENV/bin/pip" install --quiet --disable-pip-version-check "torch==$BIMRL_TORCH_VERSION"
    source "$BIMRL_ROOT/scripts/env.sh"
    torch_ok || { echo "[setup] torch install finished but $LIBTORCH has no libtorch $BIMRL_TORCH_VERSION" >&2; exit 1; }
    say "libtorch $BIMRL_TORCH_VERSION installed"
fi

ref_ok() {
    "$BIMRL_REF_VENV/bin/python" -c 'import minigrid, gymnasium, numpy
assert (minigrid.__version__, gymnasium.__version__, numpy.__version__) == ("3.3.0", "1.4.0", "2.4.6")' 2>/dev/null
}

if ref_ok; then
    say "reference MiniGrid venv ready in $BIMRL_REF_VENV"
else
    say "installing the reference MiniGrid (minigrid 3.3.0, gymnasium 1.4.0, numpy 2.4.6) into $BIMRL_REF_VENV"
    python3 -m venv "$BIMRL_REF_VENV"
    "$BIMRL_REF_VENV/bin/pip" install --quiet --disable-pip-version-check \
        minigrid==3.3.0 gymnasium==1.4.0 numpy==2.4.6
    ref_ok || { echo "[setup] reference venv is incomplete" >&2; exit 1; }
    say "reference MiniGrid venv installed"
fi

# tensorboard: its event reader checks the learner's event files (learner/tests/tensorboard_events.rs).
py_pins=(maturin==1.16.0 pytest==9.2.0 minigrid==3.3.0 gymnasium==1.4.0 numpy==2.4.6 tensorboard==2.22.0)
py_ok() {
    [[ -x $BIMRL_PY_VENV/bin/maturin ]] && "$BIMRL_PY_VENV/bin/python" -c 'import minigrid, gymnasium, numpy, pytest, tensorboard
assert (minigrid.__version__, gymnasium.__version__, numpy.__version__, pytest.__version__, tensorboard.__version__) == ("3.3.0", "1.4.0", "2.4.6", "9.2.0", "2.22.0")' 2>/dev/null
}

if py_ok; then
    say "Python package venv ready in $BIMRL_PY_VENV"
else
    say "installing ${py_pins[*]} into $BIMRL_PY_VENV"
    python3 -m venv "$BIMRL_PY_VENV"
    "$BIMRL_PY_VENV/bin/pip" install --quiet --disable-pip-version-check "${py_pins[@]}"
    py_ok || { echo "[setup] Python package venv is incomplete" >&2; exit 1; }
    say "Python package venv installed"
fi
bash "$BIMRL_ROOT/scripts/build-python.sh"
