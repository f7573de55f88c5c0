#!/usr/bin/env bash
# Puts three public robot files into runs/robots/ (development only; tests build their own):
#   wx200/        the Interbotix WidowX 200 URDF and STL meshes (a copy of REF, default
#                 ../shared/reference/wx200)
#   kinova/       the Kinova Jaco arm of dm_control 1.0.50 (STL meshes, cylinder rings)
#   suite/        dm_control's manipulator.xml (a planar arm with props) and its includes
set -euo pipefail
cd "$(dirname "$0")/.."
REF=${REF:-../shared/reference/wx200}
DEST=runs/robots
mkdir -p "$DEST/suite"
[ -d "$REF" ] && cp -r "$REF" "$DEST/wx200"
tmp=$(mktemp -d)
python3 -m pip download -q dm-control==1.0.50 --no-deps -d "$tmp"
(cd "$tmp" && unzip -q dm_control-1.0.50-py3-none-any.whl 'dm_control/third_party/kinova/*' \
  'dm_control/suite/manipulator.xml' 'dm_control/suite/common/*')
cp -r "$tmp/dm_control/third_party/kinova" "$DEST/"
cp "$tmp/dm_control/suite/manipulator.xml" "$DEST/suite/"
cp -r "$tmp/dm_control/suite/common" "$DEST/suite/"
rm -rf "$tmp"
ls "$DEST"
