#!/usr/bin/env bash
# Puts the two native libraries cash-rl links against into third_party/ (ignored by git), each
# taken from its official PyPI wheel with its licence files; nothing comes from GitHub.
#   third_party/mujoco/libmujoco.so        MuJoCo 3.17.0 (the `mujoco` wheel), for mujoco-rs
#   third_party/openblas/libscipy_openblas.so  OpenBLAS 0.3.34 (the `scipy-openblas32` wheel), the
#                                          matrix products of cash-model's networks
# Idempotent: a folder that already holds its library is left alone.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)

# fetch PACKAGE VERSION DEST LIBRARY [LINK]: LIBRARY (and the licences) from the wheel into DEST,
# LINK a symlink to it when the linker wants another name.
fetch() {
  local package=$1 version=$2 dest=$3 library=$4 link=${5:-}
  if [[ -f $dest/$library && ( -z $link || -L $dest/$link ) ]]; then
    return 0
  fi
  local tmp
  tmp=$(mktemp -d)
  python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
    "$package==$version" -d "$tmp"
  mkdir -p "$dest"
  python3 - "$tmp"/*.whl "$dest" "$library" <<'PY'
import sys, zipfile, pathlib
wheel, dest, library = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        base = name.rsplit("/", 1)[-1]
        if base in (library, "LICENSE", "LICENSE.txt", "LICENSES_THIRD_PARTY.md"):
            (dest / base).write_bytes(z.read(name))
PY
  rm -rf "$tmp"
  if [[ -n $link ]]; then
    ln -sf "$library" "$dest/$link"
  fi
  echo "$package $version: $dest/$library"
}

fetch mujoco 3.17.0 "$root/third_party/mujoco" libmujoco.so.3.17.0 libmujoco.so
fetch scipy-openblas32 0.3.34.481.3 "$root/third_party/openblas" libscipy_openblas.so
