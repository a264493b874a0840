#!/usr/bin/env bash
# Create .venv with Python 3.12 and install deform-wm plus the system libraries it needs.
# Idempotent: `make` calls it whenever pyproject.toml is newer than the venv's stamp.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: FFmpeg shared libraries for torchcodec (video decoding in LeRobot) and
# Mesa's software Vulkan driver (headless Rerun screenshots). Installed only where missing.
need=()
ldconfig -p 2>/dev/null | grep -q 'libavutil.so.57' || need+=(libavcodec59 libavformat59 libavutil57 libavdevice59 libavfilter8 libswscale6 libswresample4)
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need+=(mesa-vulkan-drivers)
if ((${#need[@]})); then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "installing system packages: ${need[*]}"
    apt-get install -y --no-install-recommends "${need[@]}" >/dev/null 2>&1 \
      || { apt-get update >/dev/null 2>&1 && apt-get install -y --no-install-recommends "${need[@]}" >/dev/null; } \
      || echo "warning: could not install ${need[*]}; video decoding falls back to PyAV, Rerun screenshots are skipped" >&2
  else
    echo "warning: missing system packages ${need[*]} (run as root with apt-get to install them)" >&2
  fi
fi

# Python 3.12 (LeRobot 0.6.1 requires it): PATH first, then pyenv's versions.
PY=""
for cand in python3.12 "$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 /root/.pyenv/versions/3.12*/bin/python3.12; do
  if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
    PY=$(command -v "$cand"); break
  fi
done
[ -n "$PY" ] || { echo "error: Python 3.12 not found (LeRobot 0.6.1 needs it); install it, e.g. 'pyenv install 3.12'" >&2; exit 1; }

# A new venv takes ~6.6 GB (torch's CUDA build): check the disk first, so that a full disk fails here
# with a clear message instead of in the middle of pip (CI once stopped with "No space left on device").
need_gb=${DEFORM_WM_MIN_FREE_GB:-9}
if ! ls -d .venv/lib/python3.12/site-packages/torch >/dev/null 2>&1; then
  free_gb=$(df -Pk . | awk 'NR == 2 {print int($4 / 1048576)}')
  if [ "$free_gb" -lt "$need_gb" ]; then
    echo "error: $(pwd) has $free_gb GB free; the virtualenv (.venv, torch's CUDA build) needs about $need_gb GB." >&2
    echo "       Free some space (old clones' .venv folders are the usual culprits) and run make again." >&2
    exit 1
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,distributed]"
touch .venv/.installed
echo "virtualenv ready: .venv ($(.venv/bin/python --version))"
