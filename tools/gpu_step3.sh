# Device call (eighth session): profile of the fastest train step (Pallas GEMM + epilogue
# kernels, pipelined K loop) beside the XLA hand-written one, then bf16 accuracy at GPU scale.
source tools/device_setup.sh
TRAIN_VARIANTS=bfloat16:exact:fused,bfloat16:exact:manual timeout 120 python3 tools/gpu_profile.py train 2>&1 \
  | grep -v warp | tee $OUT/profile.txt | grep -v "^ .*\\$" | head -70
POSES=${POSES:-1000} RUNS=${RUNS:-fused:bfloat16 autodiff:float32} STEPS=${STEPS:-2000} TLIM=${TLIM:-150} \
  bash tools/gpu_precision.sh 2>&1 | tail -16
