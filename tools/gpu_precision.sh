# Device call (seventh session): does the accuracy hold with the fast train step? The same
# data (POSES poses at 640x480), network, schedule and number of steps, trained with jax.grad of
# jax.grad in f32 (TF32: the shipped model's arithmetic) and with the hand-written backward in
# bf16 (manual, and fused Pallas GEMM + epilogue kernels); the shipped recipe (--preset gpu,
# kinematic branch at omega 3); held-out travelling-link metrics of each.
source tools/device_setup.sh >/dev/null 2>&1
python3 - <<PY 2>&1 | grep -v warp
from vsm_jax.data import collect
collect("/tmp/dataL", poses=${POSES:-2000}, width=640, height=480, points=8192, off_points=4096, progress=False, batch=32)
PY
for v in ${RUNS:-autodiff:float32 fused:bfloat16 manual:bfloat16}; do
  gi=${v%%:*}; md=${v##*:}; tag=${gi}_${md}
  timeout ${TLIM:-170} python3 -m experiments.train --preset gpu --data /tmp/dataL --out /tmp/run_$tag \
    --kin-omega0 3 --grad-impl $gi --matmul-dtype $md --steps ${STEPS:-6000} --eval-poses 20 --no-progress 2>&1 \
    | grep -v warp | tail -6 | sed "s/^/[$tag] /" | tee $OUT/precision_$tag.log
  cp /tmp/run_$tag/heldout_metrics.json $OUT/precision_${tag}_heldout.json
done
