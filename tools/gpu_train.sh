# Device call (seventh session): the train step with the hand-written backward (vsm_jax.fieldgrad)
# against jax.grad of jax.grad, in one process on one card; its kernel profile; more tile
# layouts of the fused forward kernel. Outputs under $OUT.
source tools/device_setup.sh
mkdir -p $OUT/train $OUT/fused
timeout 200 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train \
  --variants ${VARIANTS:-default,bf16,bf16-fastsin,fastsin,autodiff,autodiff-bf16-fastsin} 2>&1 | grep -v warp
timeout 150 python3 tools/gpu_profile.py train 2>&1 | grep -v warp > $OUT/train/profile.txt
grep -A12 "==" $OUT/train/profile.txt | cut -c1-150
P="timeout 60 python3 tools/gpu_fused_probe.py $OUT/fused"
for c in ${CONFIGS:-128:2:8:1:raw 256:2:16:1:raw 256:4:16:1:raw 128:2:4:1:raw 128:2:16:1:raw}; do
  $P $c 2>&1 | grep -v warp | tail -1 | cut -c1-300
done
