#!/usr/bin/env bash
# Creates the project-local Python venv (.venv) that holds the reference implementations our
# conformance tests and benchmarks compare against. Idempotent: a venv whose stamp matches the
# pinned requirements is left alone. Everything comes from the Python package index by name.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
reqs="$root/scripts/reference-requirements.txt"
stamp="$venv/.cash-requirements"
if [[ -f $stamp ]] && cmp -s "$reqs" "$stamp"; then
  exit 0
fi
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$reqs"
cp "$reqs" "$stamp"
