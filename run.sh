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
  # --no-compile, then one compileall on every core: pip byte-compiles package by package on
  # one core (17 s of torch's 25 s install). The bytecode must be written here: where
  # PYTHONDONTWRITEBYTECODE is set, imports never write it, and every process would compile
  # torch again when it imports it (4.4 s instead of 2.0 s, for each operator and test
  # process). A file that does not compile (a package's test data) only stays uncompiled.
  pip=("$venv/bin/python" -m pip install --quiet --no-compile)
  "${pip[@]}" --upgrade pip
  "${pip[@]}" "$torch_spec"
  "${pip[@]}" -e ".[dev]"
  site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  "$venv/bin/python" -m compileall -q -j 0 "$site" >/dev/null 2>&1 || true
  echo "$wanted" > "$stamp"
fi

command="${1:-}"
[ $# -gt 0 ] && shift
case "$command" in
  demo) exec "$venv/bin/relay" demo "$@" ;;
  test) exec "$venv/bin/python" -m pytest "$@" ;;
  *) echo "usage: ./run.sh demo|test [options]" >&2; exit 2 ;;
esac
