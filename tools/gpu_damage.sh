# Device call: the resilience experiment at GPU size on one H100 (extended link, and the
# wrist stuck at 90 degrees), then the damage benchmark. Runtime < 5 min; outputs in $OUT:
#   extended-link/{results.json,resilience.png,belief.png}, broken-wrist_angle-90/results.json,
#   damage-<machine>.json (python -m experiments.bench damage), summary.txt (the log's key lines).
# Targets read off: results.json recovery.time_s (<= 60 s on one H100: fine-tuning incl. the
# step's compile, which recovery.first_call_s holds, and the logged errors, recovery.eval_s);
# identify.seconds_per_observation_after_first (<= 1 s; seconds_per_observation includes the
# first compile); the bench JSON times both with compile apart (identify.seconds_per_observation,
# recovery.steady_s_per_step).
source tools/device_setup.sh
LOG=/tmp/gpu_damage.log
run() { echo "+ $*" | tee -a $LOG; "$@" 2>&1 | grep -v warp | tee -a $LOG | tail -8; }
run timeout 140 python3 -m experiments.damage --scenario extended-link --size gpu --width 640 \
  --out $OUT/extended-link
run timeout 140 python3 -m experiments.damage --scenario broken-motor --joint wrist_angle --angle 90 \
  --size gpu --width 640 --out /tmp/broken-wrist_angle-90
mkdir -p $OUT/broken-wrist_angle-90 && cp /tmp/broken-wrist_angle-90/results.json $OUT/broken-wrist_angle-90/
run timeout 90 python3 -m experiments.bench damage --size full --repeats 2 --out $OUT
grep -E "^\+|detect:|identify:|stuck-joint|recover:|recover |wrote" $LOG > $OUT/summary.txt
ls -R $OUT
