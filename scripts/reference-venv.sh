#!/usr/bin/env bash
# Creates the project-local Python venv (.venv) that holds the reference implementations our
# conformance tests and benchmarks compare against, from the Python package index by name:
#   scripts/reference-venv.sh              Gymnasium, dm_control, NumPy (scripts/reference-requirements.txt)
#   scripts/reference-venv.sh torch        and PyTorch for the TD-MPC benchmarks
#                                          (scripts/torch-requirements.txt; about 5 GB with its CUDA wheels)
#   scripts/reference-venv.sh tensorboard  TensorBoard alone, whose reader the test suite checks our
#                                          event files with (scripts/tensorboard-requirements.txt)
# Idempotent: a requirements file whose stamp in the venv matches is not installed again.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
case ${1:-} in
  "") files=("$root/scripts/reference-requirements.txt") ;;
  torch) files=("$root/scripts/reference-requirements.txt" "$root/scripts/torch-requirements.txt") ;;
  tensorboard) files=("$root/scripts/tensorboard-requirements.txt") ;;
  *) echo "reference-venv.sh: unknown set '$1' (none, torch or tensorboard)" >&2; exit 2 ;;
esac
[[ -x $venv/bin/python ]] || python3 -m venv "$venv"
for reqs in "${files[@]}"; do
  stamp="$venv/.cash-$(basename "$reqs")"
  if [[ -f $stamp ]] && cmp -s "$reqs" "$stamp"; then
    continue
  fi
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$reqs"
  cp "$reqs" "$stamp"
done
