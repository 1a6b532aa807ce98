#!/usr/bin/env bash
# Install portopt into .venv and start the browser app on the default case.
# This is the README's run command.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -d .venv ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q -e ".[imaging]"  # imaging: the app imports segmentations (docs/imaging.md)
# Compile the controller now (numba's on-disk cache; says "compiling the controller (first
# run only, ~1 min)…" only the first time, ~4 s after), so the first search is as fast as
# the later ones.
python -m portopt_core.sim.controller_cache
exec portopt serve "$@"
