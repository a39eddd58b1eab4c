#!/usr/bin/env bash
# Creates the project-local Python venv (.venv) that holds the reference implementations our
# conformance tests and benchmarks compare against, from the Python package index by name:
#   scripts/reference-venv.sh          Gymnasium, dm_control, NumPy (scripts/reference-requirements.txt)
#   scripts/reference-venv.sh torch    and PyTorch for the TD-MPC benchmarks
#                                      (scripts/torch-requirements.txt; about 5 GB with its CUDA wheels)
# Idempotent: a requirements file whose stamp in the venv matches is not installed again.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
files=("$root/scripts/reference-requirements.txt")
if [[ ${1:-} == torch ]]; then
  files+=("$root/scripts/torch-requirements.txt")
fi
[[ -x $venv/bin/python ]] || python3 -m venv "$venv"
for reqs in "${files[@]}"; do
  stamp="$venv/.cash-$(basename "$reqs")"
  if [[ -f $stamp ]] && cmp -s "$reqs" "$stamp"; then
    continue
  fi
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$reqs"
  cp "$reqs" "$stamp"
done
