# Device call (ninth session): the new defaults on one card, one process each: the train step
# (MM_TILE's 64 x 128 tiles with col_first and col_sums) against autodiff and the XLA
# hand-written step; the query bench with both fused kernels (fused_sdf's auto backend picks
# wgmma on Hopper); then accuracy at GPU scale with the new step (tools/gpu_precision.sh).
source tools/device_setup.sh
mkdir -p $OUT/train $OUT/q
timeout 120 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train \
  --variants bf16-pallas,autodiff,bf16-pallas-k64s3w8b128 2>&1 | grep -v warp
[ -n "$QUERY" ] && timeout 100 python3 -m experiments.bench query --variants default,bf16-fastsin,fused,fused-triton --out $OUT/q 2>&1 | grep -v warp | tail -12
POSES=${POSES:-1000} RUNS=${RUNS:-fused:bfloat16} STEPS=${STEPS:-2000} TLIM=${TLIM:-150} \
  bash tools/gpu_precision.sh 2>&1 | tail -16
