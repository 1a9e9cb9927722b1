#!/usr/bin/env bash
# Set up everything the tests need on this machine, then run them (the README's test command).
#
#   bash scripts/test.sh              lint, type check, all tests; installs what is missing first:
#                                     Debian packages (chromium, EGL for MuJoCo, node/npm),
#                                     a virtual environment with the `dev` extra, and the npm
#                                     test tools (axe-core) from package-lock.json
#   bash scripts/test.sh --fast       the fast tier (no browser, no slow tests), same setup
#   bash scripts/test.sh -- ARGS...   pass ARGS to pytest (e.g. -- tests/test_figures.py)
#
# Environment: STEERLAB_VENV (default .venv-test) is the virtual environment it creates or reuses.
# Apt needs root (or sudo); everything else stays inside the repository.
set -euo pipefail
cd "$(dirname "$0")/.."

marks=()
if [ "${1:-}" = "--fast" ]; then marks=(-m "not browser and not slow"); shift; fi
[ "${1:-}" = "--" ] && shift

export DEBIAN_FRONTEND=noninteractive
need_apt=()
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
dpkg -s libegl-mesa0 >/dev/null 2>&1 || need_apt+=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0)
command -v npm >/dev/null 2>&1 || need_apt+=(nodejs npm)
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need_apt+=(libusb-1.0-0)  # pyrealsense2's software-device tests
python3 -m venv --help >/dev/null 2>&1 && python3 -c "import ensurepip" 2>/dev/null || need_apt+=(python3-venv)
if [ ${#need_apt[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "installing ${need_apt[*]} with apt" >&2
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

venv="${STEERLAB_VENV:-.venv-test}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
py="$venv/bin/python"
if ! "$py" -m pip show -q torch >/dev/null 2>&1; then
  "$py" -m pip install -q --upgrade pip
  # The CPU build of torch first: a bare range would pull a multi-GB CUDA build.
  "$py" -m pip install -q torch==2.13.0
fi
"$py" -m pip install -q -e '.[dev]'

# Browser-test tools from npm (axe-core), exactly as package-lock.json pins them; never committed.
npm ci --no-audit --no-fund --silent

# The whole suite (CI) is linted and type-checked first (pyproject.toml's [tool.ruff], [tool.mypy]).
if [ ${#marks[@]} -eq 0 ] && [ $# -eq 0 ]; then
  "$venv/bin/ruff" check .
  "$venv/bin/mypy"
fi

export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec "$py" -m pytest -q "${marks[@]}" "$@"
