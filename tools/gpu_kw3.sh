# Device call: the self-model retrained with a low-frequency kinematic branch
# (--kin-omega0 3; same data recipe, network, schedule and time budget as the shipped model of
# tools/gpu_call2.sh), its held-out metrics, and
# with EXT=1 the extended-link resilience run at GPU size on it (the heads train on a CPU).
# Everything under /tmp/kw3, packed as $OUT/kw3.tgz.
source tools/device_setup.sh
F=/tmp/kw3; mkdir -p $F
pack() { tar czf $OUT/kw3.tgz -C $F . ; }
python3 - <<'PY' 2>&1 | grep -v warp | tee $F/collect.log
import time
from vsm_jax.data import collect
t = time.perf_counter()
collect("/tmp/data10k", poses=10000, width=640, height=480, points=8192, off_points=4096, progress=False, batch=32)
print(f"COLLECT 10000 poses 640x480: {time.perf_counter() - t:.1f} s incl. compile and shard writing")
PY
# MD / GI: the arithmetic of the recorded run (f32, jax.grad of jax.grad); the preset's own is
# bf16 through the Pallas step since the eighth session (MD=bfloat16 GI=auto).
timeout 340 python3 -m experiments.train --preset gpu --matmul-dtype ${MD:-float32} --grad-impl ${GI:-autodiff} --kin-omega0 ${KW:-3} --data /tmp/data10k --out /tmp/run_kw3 \
  --steps ${STEPS:-22000} --max-minutes ${TRAIN_MIN:-4.3} --eval-poses 20 --no-progress 2>&1 | grep -v warp | tee $F/train.log | tail -14
mkdir -p $F/model; cp /tmp/run_kw3/history.json /tmp/run_kw3/heldout_metrics.json $F/; cp /tmp/run_kw3/model/* $F/model/
pack
[ -n "$EXT" ] && timeout 130 python3 -m experiments.damage --scenario extended-link --size gpu --width 640 \
  --checkpoint $F/model --out $F/extended-link 2>&1 | grep -v warp | tee $F/extended-link.log | tail -10
pack; ls -la $OUT
