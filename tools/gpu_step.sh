# Device call (one short call): the train step at the paper's batch with the hand-written
# backward (bf16; XLA and Pallas GEMMs) against jax.grad of jax.grad, in one process on one
# card; the bf16 step again with XLA's Triton GEMM fusion enabled; then the accuracy check of
# tools/gpu_precision.sh at a smaller size.
source tools/device_setup.sh
mkdir -p $OUT/train $OUT/train-triton-any
timeout 150 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train \
  --variants ${VARIANTS:-bf16,autodiff,default,bf16-f32out,bf16-pallas,bf16-pallas-k64} 2>&1 | grep -v warp
XLA_FLAGS=--xla_gpu_triton_gemm_any=true timeout 60 python3 -m experiments.bench train \
  --steps-per-call 5 --out $OUT/train-triton-any --variants bf16 2>&1 | grep -v warp
POSES=${POSES:-1000} RUNS=${RUNS:-manual:bfloat16 autodiff:float32} STEPS=${STEPS:-3000} TLIM=75 \
  bash tools/gpu_precision.sh 2>&1 | tail -16
