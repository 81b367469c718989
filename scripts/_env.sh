# Shared set-up for the README's commands: a virtual environment at .venv/ in the repo root,
# (re)installed only when pyproject.toml changed. Usage: source scripts/_env.sh EXTRA
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
EXTRA="${1:-viz}"
# caches stay inside the repo (anny's ~1 GB model cache, warp kernels, matplotlib), not in $HOME
export XDG_CACHE_HOME="$ROOT/.cache"
export ANNY_CACHE_DIR="$ROOT/.cache/anny"
export MPLCONFIGDIR="$ROOT/.cache/matplotlib"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $PY"
  "$PY" -m venv .venv
fi
STAMP=".venv/.diffgrasp-$EXTRA"
WANT="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null || true)" != "$WANT" ]; then
  echo "[setup] installing diffgrasp[$EXTRA] into .venv (first run takes a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[$EXTRA]"
  echo "$WANT" > "$STAMP"
fi
# the add-on tests also run on Blender 4.2 LTS: bpy 4.2.0 in .venv-bpy42, which sees the packages of
# .venv after its own (bpy 4.2 first); where it cannot be installed (offline), they run on bpy 5.0 only
if [ "$EXTRA" = "dev" ] && [ ! -f .venv-bpy42/.diffgrasp-bpy42 ]; then
  echo "[setup] installing Blender 4.2 LTS as a module (bpy 4.2.0) into .venv-bpy42 for the add-on tests"
  rm -rf .venv-bpy42
  NUMPY="$(.venv/bin/python -c 'import numpy; print(numpy.__version__)')"
  if "$PY" -m venv .venv-bpy42 && .venv-bpy42/bin/python -m pip install -q "bpy==4.2.0" "numpy==$NUMPY"; then
    MAIN_SP="$(.venv/bin/python -c 'import site; print(site.getsitepackages()[0])')"
    OWN_SP="$(.venv-bpy42/bin/python -c 'import site; print(site.getsitepackages()[0])')"
    echo "$MAIN_SP" > "$OWN_SP/zz_diffgrasp_venv.pth"
    touch .venv-bpy42/.diffgrasp-bpy42
  else
    echo "[setup] bpy 4.2.0 could not be installed: the add-on tests run on bpy 5.0 only"
    rm -rf .venv-bpy42
  fi
fi
