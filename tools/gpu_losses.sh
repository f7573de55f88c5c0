# Device call: the paper's loss against the metric loss on the same GPU-scale data (same
# network, optimiser, schedule and time budget); held-out travelling-link metrics of each.
#   POSES (2000) poses at 640x480, MIN (2) minutes of training each.
source tools/device_setup.sh >/dev/null 2>&1
python3 - <<PY 2>&1 | grep -v warp
from vsm_jax.data import collect
collect("/tmp/dataL", poses=${POSES:-2000}, width=640, height=480, points=8192, off_points=4096, progress=False, batch=32)
PY
# MD / GI: the arithmetic of the recorded run (f32, jax.grad of jax.grad); the preset's own is
# bf16 through the Pallas step since the eighth session (MD=bfloat16 GI=auto).
for loss in paper metric; do
  timeout ${TLIM:-200} python3 -m experiments.train --preset gpu --matmul-dtype ${MD:-float32} --grad-impl ${GI:-autodiff} --loss $loss --data /tmp/dataL --out /tmp/run_$loss \
    --steps ${STEPS:-9000} --max-minutes ${MIN:-2} --eval-poses 20 --no-progress 2>&1 | grep -v warp | tail -6 | tee $OUT/loss_$loss.log
  cp /tmp/run_$loss/heldout_metrics.json $OUT/loss_${loss}_heldout.json
done
