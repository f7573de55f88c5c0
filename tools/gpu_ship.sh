# Device call after a new shipped model: planning speed and success (Tasks 1-3, 100 targets;
# Task 3 also with 8 goal states at 1 s), the extended link recovered by an attached part, and the
# broken-motor run at GPU size (the wrist stuck at 90 degrees). Everything under /tmp/ship, packed as $OUT/ship.tgz.
# In all it can run past one call's 600 s: every step packs its outputs, so a cut call keeps the
# finished ones; run the rest (e.g. the broken-motor step) in a second call.
source tools/device_setup.sh
F=/tmp/ship; mkdir -p $F/plan/g1 $F/plan/g8 $F/plan/g8t2 $F/damage
pack() { tar czf $OUT/ship.tgz -C $F . ; }
timeout 150 python3 -m experiments.bench plan --sdf-source model --out $F/plan/g1 2>&1 | grep -v warp | tee $F/plan/bench_plan.log | tail -8
pack
timeout 200 python3 -m experiments.damage --scenario extended-link --size gpu --width 640 \
  --out $F/damage/extended-link-attach 2>&1 | grep -v warp | tee $F/damage/extended-link-attach.log | tail -8
pack
timeout 130 python3 -m experiments.bench plan --sdf-source model --skip-touch --goals 8 \
  --time-limit 1 --out $F/plan/g8 2>&1 | grep -v warp | tee $F/plan/bench_plan_g8.log | tail -4
pack
# the 2 s limit (sixth session: 98/100 plans, 0.63 s a plan; at 1 s the RRT runs out of time)
timeout 160 python3 -m experiments.bench plan --sdf-source model --skip-touch --goals 8 \
  --time-limit 2 --out $F/plan/g8t2 2>&1 | grep -v warp | tee $F/plan/g8t2/log.txt | tail -3
pack
# Issue 3 probe: does XLA's Triton GEMM fusion (elementwise producers/consumers fused into the
# GEMMs) cut the train step's HBM passes? Baseline and flags in this one session.
for fl in "" "--xla_gpu_triton_gemm_any=true" "--xla_gpu_enable_triton_gemm=false"; do
  tag=$(echo "x$fl" | tr -dc 'a-z_'); mkdir -p $F/train/$tag
  XLA_FLAGS="$fl" timeout 70 python3 -m experiments.bench train --variants default,bf16-fastsin \
    --steps-per-call 5 --out $F/train/$tag 2>&1 | grep -v warp | tail -2 | sed "s/^/[$tag] /"
done
pack
timeout 200 python3 -m experiments.damage --scenario broken-motor --joint wrist_angle --angle 90 \
  --size gpu --width 640 --out $F/damage/broken-wrist_angle-90 2>&1 | grep -v warp | tee $F/damage/broken.log | tail -8
pack; ls -la $OUT
