# Device call (eighth session): tile layouts of the Pallas training kernels (occupancy: two or
# more CTAs per SM with 64-point / 64-column tiles), the column-first launch order (-cf) and the
# bias sums in the zbar kernel (-cs), against the default and the baselines, in one process.
source tools/device_setup.sh
mkdir -p $OUT/train
timeout 200 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train --variants \
  ${VARIANTS:-bf16-pallas,bf16-pallas-cs,bf16-pallas-cf,bf16-pallas-cf-cs,bf16-pallas-k64s3w4b64n128-cf,bf16-pallas-k64s3w4b64n64-cf,bf16,autodiff} \
  2>&1 | grep -v warp
