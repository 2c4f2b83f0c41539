#!/usr/bin/env bash
# The wheel folder that benchmarks/gpu_check.sh installs from on a GPU machine without network:
#
#     bash benchmarks/gpu_wheels.sh            # -> .gpu_wheels/ (or $FERRO_WHEELS), from the repository root
#
# Python 3.12, manylinux x86-64, binary wheels only, no dependencies resolved (--no-deps): each
# needed one is named. taichi 1.7.4 needs numpy, colorama, dill and rich; the device image has numpy,
# colorama and rich (with markdown-it-py, mdurl, pygments), so only dill is strictly missing, but
# colorama and rich are small and are carried too (gpu_check.sh installs a carried wheel only where
# the machine lacks that package). tomli is not needed on 3.12 (tomllib). imageio-ffmpeg (~30 MB)
# is left out on purpose: with taichi (~54 MiB) it would pass the 64 MiB a device call may carry,
# so the check writes PNG frames and the tests that need ffmpeg skip (tests/conftest.py).
set -euo pipefail
cd "$(dirname "$0")/.."
W=${FERRO_WHEELS:-.gpu_wheels}
PY=${PYTHON:-python3}
mkdir -p "$W"
"$PY" -m pip download --quiet --only-binary=:all: --no-deps --python-version 3.12 --implementation cp \
  --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$W" taichi==1.7.4 python-osc dill rich colorama
ls -l "$W"
# one version of each: two of the same package stop the install there
dups=$(ls "$W"/*.whl | xargs -n1 basename | cut -d- -f1 | tr 'A-Z.-' 'a-z__' | sort | uniq -d)
if [ -n "$dups" ]; then
  echo "gpu_wheels: more than one wheel of: $dups (delete the older ones in $W)" >&2
  exit 1
fi
bytes=$(cat "$W"/*.whl | wc -c)
echo "total: $((bytes / 1024 / 1024)) MiB in $(ls "$W"/*.whl | wc -l) wheels ($bytes bytes)"
# what travels to the device is the working tree + carried paths, 64 MiB in all
tree=$(git ls-files -co --exclude-standard -z 2>/dev/null | grep -zv "^${W#./}/" | xargs -0 cat 2>/dev/null | wc -c || echo 0)
echo "working tree (tracked + untracked, not ignored): $((tree / 1024 / 1024)) MiB; with the wheels: $(((tree + bytes) / 1024 / 1024)) MiB of 64"
if (((tree + bytes) > 62 * 1024 * 1024)); then
  echo "gpu_wheels: over 62 MiB together: the device call would refuse it" >&2
  exit 1
fi
