# Device call 2: the 10,000-pose dataset at 640x480 (timed), full-scale training (~4 min),
# held-out metrics, then step/query/mesh benchmarks with the trained model. Outputs in $OUT.
source tools/device_setup.sh
python3 - <<'PY' 2>&1 | grep -v warp
import time, json, os
from vsm_jax.data import collect
t = time.perf_counter()
collect("/tmp/data10k", poses=10000, width=640, height=480, points=8192, off_points=4096, progress=False, batch=32)
dt = time.perf_counter() - t
print(f"COLLECT 10000 poses 640x480: {dt:.1f} s incl. compile and shard writing")
json.dump({"poses": 10000, "width": 640, "height": 480, "points": 8192, "off_points": 4096,
           "seconds_incl_compile_and_write": dt}, open(os.environ["OUT"] + "/collect10k.json", "w"))
PY
timeout 420 python3 -m experiments.train --preset gpu --data /tmp/data10k --out /tmp/run_gpu \
  --steps ${STEPS:-22000} --max-minutes ${TRAIN_MIN:-4.3} --eval-poses 20 --no-progress 2>&1 | grep -v warp | tail -12
mkdir -p $OUT/model
cp /tmp/run_gpu/history.json /tmp/run_gpu/heldout_metrics.json $OUT/ ; cp /tmp/run_gpu/model/* $OUT/model/
timeout 60 python3 -m experiments.bench train --variants default,bf16-fastsin,fastsin --steps-per-call 5 --out $OUT 2>&1 | grep -v warp | tail -4
timeout 50 python3 -m experiments.bench query --variants default,bf16-fastsin,fastsin,bf16 --out $OUT 2>&1 | grep -v warp | tail -9
timeout 60 python3 -m experiments.bench eval --checkpoint /tmp/run_gpu/model --grids 128 256 --repeats 3 --out $OUT 2>&1 | grep -v warp | tail -8
ls $OUT
