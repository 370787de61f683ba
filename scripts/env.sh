# Sourced by the project's scripts: where the project-local toolchain pieces
# live. Safe to source more than once; changes nothing on disk.
BIMRL_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export BIMRL_ROOT
export BIMRL_TORCH_VERSION=2.15.0
export BIMRL_TORCH_VENV=${BIMRL_TORCH_VENV:-$BIMRL_ROOT/.venv-torch}
export BIMRL_REF_VENV=${BIMRL_REF_VENV:-$BIMRL_ROOT/.venv-minigrid}
# The engine's Python package (bimrl_minigrid) is installed and tested here.
export BIMRL_PY_VENV=${BIMRL_PY_VENV:-$BIMRL_ROOT/.venv-python}
# tch links the libtorch inside the pip wheel (LIBTORCH); the binaries get an
# rpath to it from the build scripts, so nobody needs LD_LIBRARY_PATH.
# (A glob that matches nothing yet stays literal; scripts source this file again
# after setup.sh has created the venv.)
_torch_dirs=("$BIMRL_TORCH_VENV"/lib/python3*/site-packages/torch)
export LIBTORCH=${_torch_dirs[0]}
unset _torch_dirs
export LIBTORCH_CXX11_ABI=1
unset LIBTORCH_USE_PYTORCH
# One libtorch intra-op thread per process unless the caller says otherwise.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# A target dir outside the clone is reused when the caller sets one.
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$BIMRL_ROOT/target}
