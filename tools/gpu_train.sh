# Device call (seventh session): the train step with the hand-written backward (vsm_jax.fieldgrad)
# against jax.grad of jax.grad, in one process on one card; XLA's Triton GEMM fusion on it; its
# kernel profile. Outputs under $OUT.
source tools/device_setup.sh
mkdir -p $OUT/train $OUT/train_tgany $OUT/fused
timeout 200 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train \
  --variants ${VARIANTS:-default,bf16,bf16-f32out,bf16-pallas,autodiff,autodiff-bf16-fastsin} 2>&1 | grep -v warp
XLA_FLAGS=--xla_gpu_triton_gemm_any=true timeout 100 python3 -m experiments.bench train --steps-per-call 5 \
  --out $OUT/train_tgany --variants bf16,bf16-pallas 2>&1 | grep -v warp | sed 's/^/[triton_gemm_any] /'
TRAIN_VARIANTS=${TRAIN_VARIANTS:-bfloat16:exact:manual,bfloat16:exact:fused} timeout 150 python3 tools/gpu_profile.py train 2>&1 | grep -v warp > $OUT/train/profile.txt
grep -v "^ *$" $OUT/train/profile.txt | cut -c1-150 | head -64
P="timeout 60 python3 tools/gpu_fused_probe.py $OUT/fused"
for c in ${CONFIGS:-}; do
  $P $c 2>&1 | grep -v warp | tail -1 | cut -c1-300
done
