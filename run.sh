#!/usr/bin/env bash
# Robot-Relay's two entry points. Each creates or reuses ./.venv by itself.
#   ./run.sh demo [relay demo options]   the main job (the simulated building, end to end)
#   ./run.sh test [pytest options]       the test suite
set -euo pipefail
cd "$(dirname "$0")"

venv="${RELAY_VENV:-.venv}"
python="${PYTHON:-}"
if [ -z "$python" ]; then
  for candidate in python3.11 python3.12 python3.13 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then python="$candidate"; break; fi
  done
fi
[ -n "$python" ] || { echo "run.sh: Python 3.11+ is required" >&2; exit 1; }
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
  { echo "run.sh: $python is older than 3.11" >&2; exit 1; }

# The CPU build of torch, installed deliberately first: a plain `torch` requirement would
# pull a multi-GB CUDA build. Set RELAY_TORCH to another pip spec to change it.
torch_spec="${RELAY_TORCH:-torch==2.13.0}"

if [ ! -x "$venv/bin/python" ]; then
  echo "run.sh: creating $venv" >&2
  "$python" -m venv "$venv"
fi
stamp="$venv/.robot-relay-installed"
wanted="$(cat pyproject.toml run.sh | sha256sum | cut -d' ' -f1) $torch_spec"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$wanted" ]; then
  echo "run.sh: installing Robot-Relay and its dependencies into $venv" >&2
  # --no-compile: byte-compiling all of torch took 17 s of the 25 s its install took; Python
  # compiles the modules a program imports when it first imports them (3 s once for torch).
  pip=("$venv/bin/python" -m pip install --quiet --no-compile)
  "${pip[@]}" --upgrade pip
  "${pip[@]}" "$torch_spec"
  "${pip[@]}" -e ".[dev]"
  echo "$wanted" > "$stamp"
fi

command="${1:-}"
[ $# -gt 0 ] && shift
case "$command" in
  demo) exec "$venv/bin/relay" demo "$@" ;;
  test) exec "$venv/bin/python" -m pytest "$@" ;;
  *) echo "usage: ./run.sh demo|test [options]" >&2; exit 2 ;;
esac
