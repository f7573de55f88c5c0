source tools/device_setup.sh
mkdir -p $OUT/train
timeout 200 python3 -m experiments.bench train --steps-per-call 5 --out $OUT/train \
  --variants bf16-pallas-k64,bf16-pallas-k64s2,bf16-pallas-k64s4,bf16-pallas-k32s4,bf16-pallas-k128s2,bf16-pallas,bf16,autodiff 2>&1 | grep -v warp
