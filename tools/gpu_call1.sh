# Device call 1: step/query benchmarks, the 10,000-pose dataset at 640x480, then a first
# full-scale training run. Everything that matters is written under $OUT.
source tools/device_setup.sh
set -x
python3 -m experiments.bench train --out $OUT 2>&1 | grep -v warp | tee $OUT/bench_train.log
python3 -m experiments.bench query --out $OUT 2>&1 | grep -v warp | tee $OUT/bench_query.log
python3 - <<'PY' 2>&1 | grep -v warp | tee $OUT/collect.log
import time, json, os
from vsm_jax.data import collect
t = time.perf_counter()
collect("/tmp/data10k", poses=10000, width=640, height=480, points=8192, off_points=4096, progress=True)
dt = time.perf_counter() - t
print(f"COLLECT 10000 poses 640x480: {dt:.1f} s incl. compile")
json.dump({"poses": 10000, "width": 640, "height": 480, "seconds_incl_compile": dt}, open(os.environ["OUT"] + "/collect.json", "w"))
PY
du -sh /tmp/data10k
timeout ${TRAIN_TIMEOUT:-330} python3 -m experiments.train --preset gpu --data /tmp/data10k --out /tmp/run_gpu --max-minutes ${TRAIN_MIN:-4} --steps ${STEPS:-30000} --eval-poses 20 --no-progress 2>&1 | grep -v warp | tee $OUT/train.log
cp /tmp/run_gpu/history.json /tmp/run_gpu/heldout_metrics.json $OUT/ 2>/dev/null
mkdir -p $OUT/model && cp /tmp/run_gpu/model/* $OUT/model/ 2>/dev/null
ls -la $OUT
