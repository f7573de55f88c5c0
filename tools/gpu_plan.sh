# Device call: planning speed on one GPU with the shipped pretrained self-model and the shipped
# end-effector head (assets/pretrained/widowx200/ee_head.npz; nothing from runs/ is needed).
#   1. `python -m experiments.bench plan --sdf-source model`: Tasks 1 and 2 with all 100 seeded
#      targets in one vmapped jitted call each (2048 inits x 500 Adam steps, compile apart),
#      then Task 3 (1 goal, 1 s RRT* limit) timed per plan, every path replayed in MuJoCo.
#   2. Task 3 again with the README's other setting (--goals 8 --time-limit 3), Task 3 only.
# Outputs in $OUT: g1/plan-<machine>.json, g8/plan-<machine>.json, bench_plan.log (< 4 min).
source tools/device_setup.sh
mkdir -p "$OUT/g1" "$OUT/g8"
{
  echo "== git $(git rev-parse --short HEAD 2>/dev/null)  $(date -u +%FT%TZ)"
  echo "== 1: Tasks 1, 2 (100 targets, 2048 x 500) and Task 3 (1 goal, 1 s)"
  timeout 170 python3 -m experiments.bench plan --sdf-source model --out "$OUT/g1" 2>&1 | grep -v warp
  echo "== 2: Task 3 only, 8 goals, 3 s limit"
  timeout 55 python3 -m experiments.bench plan --sdf-source model --skip-touch --goals 8 \
    --time-limit 3 --out "$OUT/g8" 2>&1 | grep -v warp
  nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
} 2>&1 | tee "$OUT/bench_plan.log"
ls -R "$OUT"
