#!/usr/bin/env bash
# Installs everything the build, the tests and the main job need, idempotently:
#   * Debian packages (OpenCV 4.6 + libclang for the `opencv` crate, pkg-config, DejaVu fonts for
#     the study plots, Chromium for the headless web-viewer check of the Rerun recording),
#   * a project-local Python venv `.venv` with torch (libtorch for `tch`), onnxruntime (for `ort`),
#     onnx and rerun-sdk (viewer + CLI), pinned in scripts/requirements.txt.
# A second run with everything present returns in well under a second.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

APT_PACKAGES=(libopencv-dev clang libclang-dev pkg-config fonts-dejavu-core chromium)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

VENV="$ROOT/.venv"
REQ="$ROOT/scripts/requirements.txt"
STAMP="$VENV/.requirements.sha256"
want="$(sha256sum "$REQ" | cut -d' ' -f1)"
if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$want" ]]; then
  PY="${PYTHON:-python3}"
  [[ -x "$VENV/bin/python" ]] || { echo "setup: creating venv $VENV"; "$PY" -m venv "$VENV"; }
  echo "setup: installing Python packages from $REQ (first time: a few minutes, ~5 GB)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$REQ"
  "$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true
  echo "$want" >"$STAMP"
fi
