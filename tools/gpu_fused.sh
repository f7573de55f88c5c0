# Device call: bisect and sweep the fused forward kernel, one process per configuration.
source tools/device_setup.sh >/dev/null 2>&1
P="timeout ${T:-75} python3 tools/gpu_fused_probe.py $OUT"
$P trivial 2>&1 | grep -v warp | tail -3
$P 128:2:8:1:exact 1048576 2>&1 | grep -v warp | tail -4
for c in ${CONFIGS:-128:2:8:1 64:2:4:1 128:2:8:3 128:1:8:1 256:2:8:1 64:1:4:1}; do $P $c 2>&1 | grep -v warp | tail -2; done
$P xla 2>&1 | grep -v warp | tail -1
