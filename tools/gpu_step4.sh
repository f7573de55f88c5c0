# Device call (eighth session): tile layouts of the Pallas training kernels (occupancy: two or
# more CTAs per SM with 64-point / 64-column tiles), the column-first launch order (-cf) and the
# bias sums in the zbar kernel (-cs), against the default and the baselines, in one process.
source tools/device_setup.sh
mkdir -p $OUT/train
timeout 200 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train --variants \
  ${VARIANTS:-bf16-pallas,bf16-pallas-cs,bf16-pallas-cf,bf16-pallas-cf-cs,bf16-pallas-k64s3w4b64n128-cf,bf16-pallas-k64s3w4b64n64-cf,bf16-pallas-k64s3w8b64n256,bf16,autodiff} \
  2>&1 | grep -v warp
# the fused forward kernel with f16 GEMMs beside the default bf16 one (16.8 M points, one pose)
for c in 128:2:8:1:raw 128:2:8:1:raw:f16; do
  timeout 60 python3 tools/gpu_fused_probe.py $OUT $c 2>&1 | grep -v warp | tail -1
done
# kernel profile of the Pallas step with both written changes on (compare with
# results/gpu-train-8/profile-H200-call3.txt)
MM_TILE='{"col_first": true, "col_sums": true}' TRAIN_VARIANTS=bfloat16:exact:fused timeout 90 \
  python3 tools/gpu_profile.py train 2>&1 | grep -v warp | tee $OUT/profile.txt | grep "pid=1 \|device kernels" | head -30
