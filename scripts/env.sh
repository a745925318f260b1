# Sourced by the Makefile (and by you, for a shell that builds and runs the project by hand):
#   source scripts/env.sh
# Sets what the native stacks need at build and run time; nothing else needs setting by a user.
_KGRL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export KGRL_ROOT="$_KGRL_ROOT"
export VIRTUAL_ENV="$_KGRL_ROOT/.venv"
case ":$PATH:" in *":$VIRTUAL_ENV/bin:"*) ;; *) export PATH="$VIRTUAL_ENV/bin:$PATH" ;; esac
_site="$(ls -d "$VIRTUAL_ENV"/lib/python3*/site-packages 2>/dev/null | head -n1)"
# tch: link against the venv's PyTorch (torch-sys runs the venv's `python` to locate it).
export LIBTORCH_USE_PYTORCH=1
if [[ -n "$_site" ]]; then
  case ":${LD_LIBRARY_PATH:-}:" in
    *":$_site/torch/lib:"*) ;;
    *) export LD_LIBRARY_PATH="$_site/torch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
  esac
  # ort: load-dynamic of the PyPI onnxruntime's shared library.
  _ort="$(ls "$_site"/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n1)"
  [[ -n "$_ort" ]] && export ORT_DYLIB_PATH="$_ort"
  # sim-arm: the Panda model of the gym-hil wheel (override with KGRL_PANDA_ASSETS).
  export KGRL_PANDA_ASSETS="${KGRL_PANDA_ASSETS:-$_site/gym_hil/assets}"
fi
# OpenCV's sample data (Debian's opencv-doc): the real chessboard images left01–14.jpg and
# OpenCV's calibration of them, left_intrinsics.yml (override with KGRL_OPENCV_SAMPLES).
export KGRL_OPENCV_SAMPLES="${KGRL_OPENCV_SAMPLES:-/usr/share/doc/opencv-doc/examples/data}"
# mujoco-rs: link (build) and load (run) the mujoco wheel's library (scripts/setup.sh links it).
export MUJOCO_DYNAMIC_LINK_DIR="$VIRTUAL_ENV/mujoco-lib"
case ":${LD_LIBRARY_PATH:-}:" in
  *":$MUJOCO_DYNAMIC_LINK_DIR:"*) ;;
  *) export LD_LIBRARY_PATH="$MUJOCO_DYNAMIC_LINK_DIR${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
esac
# A persistent target dir outside the clone, so a fresh clone on the same machine (CI) reuses the
# compiled dependencies. Override with CARGO_TARGET_DIR.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/kgrl/target}"
unset _site _ort _KGRL_ROOT
