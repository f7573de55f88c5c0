# One device call for this session's GPU measurements (one setup, one machine, ~5 min):
#   1. planning speed: `experiments.bench plan` (Tasks 1 and 2 with all 100 targets, Task 3
#      timed per plan; what tools/gpu_plan.sh runs first),
#   2. the extended-link resilience run at GPU size (identification and recovery times; the
#      first run of tools/gpu_damage.sh),
#   3. with FULL=1 also the rest of both scripts and the fused-kernel variants.
# Everything lands under /tmp/final, packed as $OUT/final.tgz (the device returns <= 8 files).
source tools/device_setup.sh
F=/tmp/final; mkdir -p $F/plan/g1 $F/plan/g8 $F/damage
timeout 170 python3 -m experiments.bench plan --sdf-source model --out $F/plan/g1 2>&1 | grep -v warp | tee $F/plan/bench_plan.log
timeout 140 python3 -m experiments.damage --scenario extended-link --size gpu --width 640 \
  --out $F/damage/extended-link 2>&1 | grep -v warp | tee $F/damage/extended-link.log | tail -25
if [ -n "$FULL" ]; then
  timeout 55 python3 -m experiments.bench plan --sdf-source model --skip-touch --goals 8 \
    --time-limit 3 --out $F/plan/g8 2>&1 | grep -v warp | tee -a $F/plan/bench_plan.log
  timeout 140 python3 -m experiments.damage --scenario broken-motor --joint wrist_angle --angle 90 \
    --size gpu --width 640 --out $F/damage/broken-wrist_angle-90 2>&1 | grep -v warp | tail -8
  for c in 128:2:8:1 128:2:8:1:raw xla; do
    timeout 45 python3 tools/gpu_fused_probe.py $F $c 2>&1 | grep -v warp | tail -1
  done
fi
tar czf $OUT/final.tgz -C $F . && ls -la $OUT
