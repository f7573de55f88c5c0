# Device call (ninth session): the Mosaic GPU forward kernel (vsm_jax.fused_wgmma) beside the
# Triton one in one session, then the Pallas training-kernel tile variants of gpu_step4.sh.
source tools/device_setup.sh
mkdir -p $OUT/train
for c in ${FWD:-wgmma:5 128:2:8:1:raw wgmma:5:pp}; do
  MOSAIC_GPU_DUMP_PTXAS=1 timeout ${FWD_T:-120} python3 tools/gpu_fused_probe.py $OUT $c 2>&1 | grep -v warp \
    | grep -i "start\|registers\|spill\|error\|points_per\|Traceback\|Error" | cut -c1-600 | tail -12
done
timeout ${TRAIN_T:-170} python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train --variants \
  ${VARIANTS:-bf16-pallas,bf16-pallas-cf,bf16-pallas-cf-cs,bf16-pallas-k64s3w4b64n64-cf,bf16-pallas-cs,autodiff} \
  2>&1 | grep -v warp
