#!/usr/bin/env bash
# The whole pipeline on three public robot files, unmodified, on a CPU at `make train`'s sizes:
# collect (the cpu preset: 1,000 poses, five 160x120 cameras), train (the cpu preset, ending
# with its held-out report), evaluate (meshes and Chamfer), plan (Task 1, touch with any part)
# and damage (a broken motor: the second moved joint, 30 % into its range), each a `vsm-jax` command; every
# choice is the file's or derived from it, bar the manipulator's cameras (below).
#
#   bash tools/fetch_robots.sh      # once: the files into runs/robots/
#   bash tools/robots_cpu.sh [NAME...]   (wx200 jaco manipulator; default all)
#
# Writes runs/robots-cpu/NAME/{data,run,eval,plan,damage} and one log a robot; the summary of
# every stage's numbers is results/robots-cpu/NAME.json.
set -uo pipefail
cd "$(dirname "$0")/.."
VSM="${VPY:-.venv/bin/python} -m vsm_jax.cli.main"
export MUJOCO_GL=${MUJOCO_GL:-egl}
declare -A FILE=(
  [wx200]=runs/robots/wx200/wx200_gripper.urdf
  [jaco]=runs/robots/kinova/jaco_arm.xml
  [manipulator]=runs/robots/suite/manipulator.xml
)
# the manipulator's own camera looks from 16 m at 4 degrees, one side only: the five-camera rig
declare -A EXTRA=([manipulator]="--cameras rig")
[ $# -gt 0 ] || set -- wx200 jaco manipulator
mkdir -p results/robots-cpu
for name in "$@"; do
  f=${FILE[$name]:?unknown robot $name}
  [ -f "$f" ] || { echo "robots_cpu.sh: error: $f is missing (run tools/fetch_robots.sh)" >&2; exit 2; }
  W=runs/robots-cpu/$name
  mkdir -p "$W"
  log=$W/log.txt
  : >"$log"
  t() { local s=$(date +%s); "$@" >>"$log" 2>&1; local rc=$?; echo "$(( $(date +%s) - s ))s rc=$rc: $*" | tee -a "$log"; }
  t $VSM collect --robot "$f" ${EXTRA[$name]:-} --out "$W/data" --preset cpu --no-progress
  t $VSM train --data "$W/data" --out "$W/run" --overwrite --no-progress
  t $VSM evaluate --checkpoint "$W/run" --grid 96 --poses 5 --out "$W/eval"
  t $VSM plan --task touch-any --checkpoint "$W/run" --preset cpu --num-targets 10 --out "$W/plan"
  # the second moved joint stuck 30 % of the way into its range (degrees, mm for a slide joint)
  read -r j2 ang < <(${VPY:-.venv/bin/python} -c "import json; from vsm_jax.robot.description import load_robot; r = load_robot(json.load(open('$W/data/meta.json'))['robot']); print(r.joint_names[1], round(float((r.lower[1] + 0.3 * (r.upper[1] - r.lower[1])) * r.display_scale[1])))" 2>>"$log")
  t $VSM damage --scenario broken-motor --joint "$j2" --angle "$ang" --checkpoint "$W/run" --size cpu \
    --out "$W/damage" --no-progress
  ${VPY:-.venv/bin/python} tools/robots_summary.py "$name" "$f" "$W" "results/robots-cpu/$name.json"
done
