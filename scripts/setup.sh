#!/usr/bin/env bash
# Installs everything endostereo needs on a fresh Debian/Ubuntu machine, skipping what is there.
# Idempotent: a second run installs nothing. Used by .ci/run and scripts/sample.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
SUDO=""; [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"

# System libraries: open3d 0.20 needs libusb-1.0 at import, OpenCV/Open3D need libGL and libgomp.
apt_pkgs=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || apt_pkgs+=(libusb-1.0-0)
have_lib 'libGL.so.1'      || apt_pkgs+=(libgl1)
have_lib 'libgomp.so.1'    || apt_pkgs+=(libgomp1)
have_lib 'libEGL.so.1'     || apt_pkgs+=(libegl1)
# A C compiler builds STTR's fused CPU attention at first use (without one it runs on torch's operators, slower).
command -v cc >/dev/null || command -v gcc >/dev/null || apt_pkgs+=(gcc)
if [ "${ENDOSTEREO_WITH_BROWSER:-0}" = 1 ] && ! command -v chromium >/dev/null; then
  apt_pkgs+=(chromium)
fi
if [ ${#apt_pkgs[@]} -gt 0 ]; then
  echo "[setup] apt-get install ${apt_pkgs[*]}"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${apt_pkgs[@]}" >/dev/null
fi

# torch first: this kind of machine keeps a CPU build of 2.13.0 on local disk; an unpinned
# 'torch' would download a CUDA build of several GB.
if ! $PY -c 'import torch' 2>/dev/null; then
  echo "[setup] pip install torch==2.13.0"
  $PY -m pip install -q torch==2.13.0 || $PY -m pip install -q torch
fi
if ! $PY -c 'import endostereo, open3d, cv2, rerun, kornia, OpenEXR, yaml, tqdm, pytest, ray, skimage' 2>/dev/null \
   || [ "$($PY -c 'import endostereo, pathlib; print(pathlib.Path(endostereo.__file__).resolve().parent.parent)' 2>/dev/null)" != "$(pwd)" ]; then
  echo "[setup] pip install -e .[test,batch,train]"
  $PY -m pip install -q -e '.[test,batch,train]'
fi
