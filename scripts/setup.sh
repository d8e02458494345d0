#!/usr/bin/env bash
# Sets up fgbench on a fresh machine: system libraries for offscreen MuJoCo rendering, a virtual
# environment in .venv, torch + torchvision, then fgbench itself (editable) with its test extras.
# Safe to re-run: it skips what is already in place.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3

# 1. Offscreen rendering: MuJoCo renders through EGL (Mesa's software driver here) or OSMesa.
missing=()
ldconfig -p | grep -q 'libEGL.so.1' || missing+=(libegl1 libegl-mesa0)
ldconfig -p | grep -q 'libOSMesa.so' || missing+=(libosmesa6)
ldconfig -p | grep -q 'libGL.so.1' || missing+=(libgl1 libgl1-mesa-dri)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing rendering libraries: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: WARNING: missing rendering libraries (${missing[*]}); image tasks will not render." >&2
    echo "setup: install them with: sudo apt-get install -y ${missing[*]}" >&2
  fi
fi

# 1b. A headless browser: tests/test_report.py opens the `fgbench report` page in it.
if ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing chromium (headless browser for the report test)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "setup: WARNING: chromium is missing; tests/test_report.py will fail." >&2
    echo "setup: install it with: sudo apt-get install -y chromium" >&2
  fi
fi

# 2. Virtual environment.
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)

# 3. torch and torchvision first, as the matching pair pinned in pyproject.toml (see the comment
#    there), so nothing installed later pulls a different torch.
"${PIP[@]}" install torch==2.14.1 torchvision==0.29.1

# 4. fgbench (editable, so a git pull needs no reinstall) with its test extras.
"${PIP[@]}" install -e '.[test]'

# Remember what was installed so `make` re-runs this only when pyproject.toml changes.
sha256sum pyproject.toml > .venv/.fgbench-installed
echo "setup: done ($(.venv/bin/python -c 'import fgbench; print("fgbench", fgbench.__version__)'))"
