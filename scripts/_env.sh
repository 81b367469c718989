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
