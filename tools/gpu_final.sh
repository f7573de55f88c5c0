# One device call for this session's GPU measurements (one setup, one machine, < 10 min):
#   1. two more tile variants of the fused forward kernel (tools/gpu_fused_probe.py),
#   2. the resilience runs at GPU size (tools/gpu_damage.sh without its bench line),
#   3. planning speed (tools/gpu_plan.sh).
# Everything lands under /tmp/final, packed as $OUT/final.tgz (the device returns <= 8 files).
source tools/device_setup.sh
F=/tmp/final; mkdir -p $F/damage $F/plan
# on an H100 (measured there before): the unreduced-sine variant beside the default tile; on
# another card: the default tile with the XLA baseline in the same run
nvidia-smi --query-gpu=name --format=csv,noheader | grep -q H100 && FUSED=${FUSED_H100-128:2:8:1 128:2:8:1:raw}
for c in ${FUSED-128:2:8:1 xla}; do
  timeout 45 python3 tools/gpu_fused_probe.py $F $c 2>&1 | grep -v warp | tail -1
done
sed '/device_setup.sh/d; /experiments.bench damage/d' tools/gpu_damage.sh | OUT=$F/damage bash
sed '/device_setup.sh/d' tools/gpu_plan.sh | OUT=$F/plan bash
tar czf $OUT/final.tgz -C $F . && ls -la $OUT
