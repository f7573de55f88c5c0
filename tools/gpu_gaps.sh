# Device call: the two GPU runs never made on the shipped model (Task 3 with 8 goal states at a
# 1 s limit; the wrist stuck at 90 degrees at GPU size), from tools/gpu_ship.sh. Packed as $OUT/gaps.tgz.
source tools/device_setup.sh
F=/tmp/gaps; mkdir -p $F/plan/g8 $F/damage
pack() { tar czf $OUT/gaps.tgz -C $F . ; }
timeout 120 python3 -m experiments.bench plan --sdf-source model --skip-touch --goals 8 \
  --time-limit 1 --out $F/plan/g8 2>&1 | grep -v warp | tee $F/plan/bench_plan_g8.log | tail -4
pack
timeout 120 python3 -m experiments.damage --scenario broken-motor --joint wrist_angle --angle 90 \
  --size gpu --width 640 --out $F/damage/broken-wrist_angle-90 2>&1 | grep -v warp | tee $F/damage/broken.log | tail -8
pack; ls -la $OUT
