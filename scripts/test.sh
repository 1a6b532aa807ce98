#!/usr/bin/env bash
# Install everything the tests need into .venv (Chromium included) and run them.
# This is the README's test command; .ci/run calls it.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1 && [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-dejavu-core >/dev/null
  else
    echo "note: Chromium not found (/usr/bin/chromium); browser tests will be skipped" >&2
  fi
fi
PY=${PYTHON:-python3}
[ -d .venv ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q -e ".[test]"
ruff check .
# --fast: the inner loop, everything but the browser tests and the tests that start
# processes of their own (tests/conftest.py marks them). Two xdist workers by default
# (PORTOPT_TEST_WORKERS); a test module stays on one worker (its fixtures are per module).
args=()
for a in "$@"; do
  if [ "$a" = --fast ]; then args+=(-m "not browser and not processes"); else args+=("$a"); fi
done
python -m pytest -n "${PORTOPT_TEST_WORKERS:-2}" --dist loadfile ${args[@]+"${args[@]}"}
