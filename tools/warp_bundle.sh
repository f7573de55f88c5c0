#!/usr/bin/env bash
# MuJoCo Warp for a GPU machine that receives files in pieces of limited size: packs
# mujoco-warp and warp-lang (CPython 3.12, manylinux x86-64) into one xz archive of their
# unpacked files and splits it into parts, each in its own folder, so that the parts can
# arrive one at a time and the machine puts them back together (`bash tools/gpu_run.sh warp`).
#
#   bash tools/warp_bundle.sh [--part-mb 40] [--out .warp]
#
# The warp-lang wheel is 150 MB; its files without warp-clang.so (the LLVM that builds CPU
# kernels, unused on a GPU: warp loads it only where present), the examples and the tests
# pack to ~82 MB. Writes OUT/p0/, OUT/p1/, ... (bundle.part.NN) and OUT/pK/MANIFEST in every
# part folder: the part count and the archive's sha256. mujoco-warp 4.0.0 declares
# mujoco>=3.13 and runs with the pinned mujoco 4.0.1; later releases want mujoco>=4.1.
set -euo pipefail
CALLER=$PWD
cd "$(dirname "$0")/.."

PART_MB=40
OUT=.warp
while [ $# -gt 0 ]; do
  case "$1" in
    --part-mb|--out)
      [ $# -ge 2 ] || { echo "warp_bundle.sh: error: $1 needs a value" >&2; exit 2; }
      if [ "$1" = --out ]; then OUT=$2; else PART_MB=$2; fi
      shift ;;
    *) echo "warp_bundle.sh: error: unknown option $1" >&2; exit 2 ;;
  esac
  shift
done
case $PART_MB in ''|*[!0-9]*|0) echo "warp_bundle.sh: error: --part-mb must be a positive whole number" >&2; exit 2 ;; esac
[ -n "$OUT" ] || { echo "warp_bundle.sh: error: --out needs a folder" >&2; exit 2; }
OUT=$(cd "$CALLER" && mkdir -p "$(dirname "$OUT")" && cd "$(dirname "$OUT")" && pwd)/$(basename "$OUT")
[ -e "$OUT" ] && { echo "warp_bundle.sh: error: $OUT exists; remove it first" >&2; exit 2; }

TMP=$(mktemp -d /tmp/warp_bundle.XXXXXX)
trap 'rm -rf "$TMP"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$TMP/whl" mujoco-warp==4.0.0 warp-lang==1.20.1
mkdir -p "$TMP/site"
for w in "$TMP"/whl/*.whl; do (cd "$TMP/site" && python3 -m zipfile -e "$w" .); done
rm -rf "$TMP/site/warp/bin/warp-clang.so" "$TMP/site/warp/examples" "$TMP/site/warp/tests"
tar -C "$TMP/site" -cf - . | xz -T0 -9 >"$TMP/bundle.tar.xz"
SHA=$(sha256sum "$TMP/bundle.tar.xz" | cut -d' ' -f1)
mkdir -p "$TMP/parts"
split -b "${PART_MB}M" -d "$TMP/bundle.tar.xz" "$TMP/parts/bundle.part."
N=$(ls "$TMP/parts" | wc -l)
mkdir -p "$OUT"
k=0
for f in "$TMP"/parts/bundle.part.*; do
  mkdir -p "$OUT/p$k"
  mv "$f" "$OUT/p$k/"
  printf 'parts %s\nsha256 %s\n' "$N" "$SHA" >"$OUT/p$k/MANIFEST"
  k=$((k + 1))
done
echo "$OUT: $N parts of at most $PART_MB MB, sha256 $SHA"
du -sh "$OUT"/p*
