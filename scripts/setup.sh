#!/usr/bin/env bash
# Idempotent setup: a virtual environment at .venv in the checkout with heli_torch
# installed (editable) and its dev + benchmark extras. Re-running is cheap: the install
# is skipped while pyproject.toml is unchanged since the last successful install.
# Wheels are cached by uv (~/.cache/uv), so a second machine setup does not re-download
# the (large, CUDA-build) torch wheels from PyPI.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for c in "${HELI_PYTHON:-}" python3.12 "$(pyenv root 2>/dev/null)/versions/3.12"*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
    [ -n "$c" ] || continue
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      command -v "$c"; return 0
    fi
  done
  return 1
}

stamp=.venv/.heli_torch_installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ -x .venv/bin/python ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
   && .venv/bin/python -c 'import heli_torch, torch, lerobot, hydra' 2>/dev/null; then
  echo "setup: .venv is up to date"
  exit 0
fi

PY=$(find_python) || { echo "setup: Python 3.12 not found (lerobot needs 3.12); set HELI_PYTHON=/path/to/python3.12" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if [ ! -x .venv/bin/uv ]; then
  .venv/bin/python -m pip --version >/dev/null 2>&1 || .venv/bin/python -m ensurepip --upgrade >/dev/null
  .venv/bin/python -m pip install --quiet --disable-pip-version-check uv
fi
# --compile-bytecode: the commands import torch, lerobot and datasets; where PYTHONDONTWRITEBYTECODE is set
# (CI images often set it) every import would compile them again (about 10 s of CPU per command)
.venv/bin/uv pip install --quiet --compile-bytecode --python .venv/bin/python -e '.[dev,bench]'
echo "$want" > "$stamp"
echo "setup: .venv ready ($(.venv/bin/python --version))"
