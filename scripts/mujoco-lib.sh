#!/usr/bin/env bash
# Puts MuJoCo 3.17.0's shared library, taken from the official PyPI wheel, into third_party/mujoco
# (ignored by git), with the `libmujoco.so` name mujoco-rs links against and the wheel's licences.
# Idempotent: a folder that already holds the library is left alone. Nothing comes from GitHub.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
dest="$root/third_party/mujoco"
version=3.17.0
if [[ -f $dest/libmujoco.so.$version && -L $dest/libmujoco.so ]]; then
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
  "mujoco==$version" -d "$tmp"
wheel=$(ls "$tmp"/mujoco-"$version"-*.whl)
mkdir -p "$dest"
python3 - "$wheel" "$dest" "$version" <<'PY'
import sys, zipfile, pathlib
wheel, dest, version = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        base = name.rsplit("/", 1)[-1]
        if base == f"libmujoco.so.{version}" or base in ("LICENSE", "LICENSES_THIRD_PARTY.md"):
            (dest / base).write_bytes(z.read(name))
PY
ln -sf "libmujoco.so.$version" "$dest/libmujoco.so"
echo "MuJoCo $version library in $dest"
