#!/usr/bin/env bash
# Runs one named job on a bare GPU machine and writes its logs and JSON to an output folder.
#
#   bash tools/gpu_run.sh [--out DIR] [--pack] JOB [ARGS...]
#   bash tools/gpu_run.sh --list
#
# Set-up, once per machine (later jobs skip it): installs the wheels in .whl/ (mujoco,
# mujoco-mjx, trimesh, ompl, ... that a CUDA image of jax lacks) into /tmp/site, unpacks the
# GL loader packages in .gl/ (MuJoCo's EGL renderer) and sets MUJOCO_GL=egl. Without
# .whl/ the current Python environment is used as is. Every job's folder gets machine.txt:
# the card, its driver, jax and its devices, the commit.
#
# Each job writes to DIR/JOB/ (DIR: $OUT, else ./gpu-out). --pack instead works in
# /tmp/gpu_run/JOB and packs it into DIR/JOB.tgz after every step, so a job cut off at its
# time limit keeps what it finished (and a machine that returns few files returns one).
# ARGS go to the job's main command; environment variables named below tune the others.
# Several jobs in one command: bash tools/gpu_run.sh bench-train && bash tools/gpu_run.sh bench-query
#
# Jobs (the CPU equivalent, where there is one, in brackets):
#   info                 only machine.txt: the card, driver, jax and its devices
#   test [PYTEST ARGS]   the test suite on the GPU (default: the kernel and model tests)
#   collect-10k          the paper's dataset, 10,000 poses x 5 cameras at 640x480, timed end to
#                        end incl. compile and shard writing (BATCH poses a call, default the
#                        device's) -> collect10k.json; the data stays in
#                        /tmp/data10k for train-gpu in the same command   [make collect]
#   train-gpu [ARGS]     the shipped model's recipe: collect-10k if needed, then
#                        `experiments.train --preset gpu --kin-omega0 3 --steps 22000
#                        --max-minutes 4.3 --eval-poses 20 ARGS` -> model/, history.json,
#                        heldout_metrics.json, train.log. The shipped model was trained in f32
#                        through jax.grad of jax.grad: ARGS="--matmul-dtype float32 --grad-impl
#                        autodiff"; without them the preset trains in bf16 through the Pallas step
#   losses               the paper's loss against the metric loss on the same data: POSES (2000)
#                        poses at 640x480, STEPS (9000) steps or MIN (2) minutes each, in
#                        MD/GI (float32/autodiff) arithmetic -> loss_{paper,metric}{.log,_heldout.json}
#   precision            accuracy of train-step variants on the same data: RUNS ("autodiff:float32
#                        fused:bfloat16", grad-impl:matmul-dtype[:kernel flags, e.g.
#                        fuse-out,fuse-coord]), POSES (1000), STEPS (2000)
#                        -> precision_<variant>{.log,_heldout.json}
#   bench-collect [ARGS] `experiments.bench collect --full --backends analytic,mjx --sizes
#                        320x240,640x480`                                  [make bench-collect]
#   bench-render [ARGS]  `experiments.bench render --size 640x480 --poses 2048 --batch 32`: the
#                        depth backends alone (analytic, mjx; warp where installed) [make bench-render]
#   bench-train [ARGS]   `experiments.bench train --steps-per-call 5 --variants VARIANTS`
#                        (VARIANTS: autodiff,default,bf16,bf16-pallas)       [make bench-train]
#   xla-flags [ARGS]     bench-train's VARIANTS (autodiff,autodiff-bf16-fastsin) under XLA_FLAGS unset,
#                        --xla_gpu_triton_gemm_any=true and --xla_gpu_enable_triton_gemm=false,
#                        one process each -> default/, triton-gemm-any/, cublas-only/
#   bench-query [ARGS]   `experiments.bench query --variants default,bf16-fastsin,fused,fused-triton`
#                                                                          [make bench-query]
#   bench-eval [ARGS]    `experiments.bench eval --checkpoint CKPT --grids 128 256 --repeats 3`
#                        (CKPT: assets/pretrained/widowx200)                  [make bench-eval]
#   bench-plan [ARGS]    `experiments.bench plan --sdf-source model ARGS`, e.g. ARGS="--skip-touch
#                        --goals 8 --time-limit 2"                           [make bench-plan]
#   bench-damage [ARGS]  `experiments.bench damage --size full --repeats 2` [make bench-damage]
#   bench-scaling [ARGS] `experiments.bench scaling` over every local GPU   [make bench-scaling]
#   damage SCENARIO [ARGS]  `experiments.damage --scenario SCENARIO --size gpu --width 640 ARGS`,
#                        e.g. `damage broken-motor --joint wrist_angle --angle 90`   [make damage]
#   profile [WHAT...]    tools/gpu_profile.py (train, query, collect): top kernels by GPU time;
#                        TRAIN_VARIANTS and KERNEL_CONFIG as that script reads them -> profile.txt
#   speed [ARGS]         tools/gpu_speed.py: the forward-kernel schedules (WgmmaConfig), the
#                        train-step variants and a kernel profile of the default step, one
#                        process each under its own limit, within BUDGET (400) s -> summary.jsonl,
#                        one folder of logs a variant; ARGS e.g. --only forward --tags fwd-pipe
#   robots [ARGS]        tools/gpu_robots.py: the WidowX URDF, the Jaco and dm_control's manipulator
#                        (fetched into runs/robots by tools/fetch_robots.sh, sent with the tree):
#                        collect, train the gpu preset, held-out report against the scene box
#                        -> robots.json, models.tgz                      [tools/robots_cpu.sh]
#                        (up to 120 s of collection and 3 min of training a robot: one robot a
#                        command, e.g. --robots jaco=runs/robots/kinova/jaco_arm.xml, fits T=560)
#   depth-check FILE [ARGS]  tools/depth_check.py: the MJX depth of a robot file against its exact
#                        SDF, in f32 and in the device's default (TF32) products -> depth_check.json
#   warp [ARGS]          MuJoCo Warp's batch renderer beside the closed-form depth
#                        (`experiments.bench render`): the WidowX at 640x480 (2048 poses, batch
#                        64) and the collection through it (64 poses, then 10,000), then every
#                        mesh robot in runs/robots at 160x120 beside MJX, and 1,000 of its poses
#                        at 640x480 collected through Warp -> render*.json, collect*.json,
#                        logs. Needs the wheels set up and the parts of tools/warp_bundle.sh in
#                        .warp/; the parts may come in separate runs on
#                        one machine (each run adds what its .warp/ holds to /tmp/warp-parts; a
#                        run that finds parts missing says which it has, keeps them and stops)
#   probe [CONFIG...]    tools/gpu_fused_probe.py, one process per configuration (default:
#                        wgmma:5 128:2:8:1:raw xla; `trivial` checks that Pallas runs at all);
#                        PTXAS=1 adds Mosaic GPU's ptxas report -> fused_probe.jsonl, probe.log
#   rate [ITERS]         tools/wgmma_rate.py: the tensor cores' and the MUFU's rates for the
#                        forward kernel's blocks alone, and GEMMs beside another warpgroup's
#                        sines (ITERS: 4000) -> wgmma_rate.jsonl
#   tune [ARGS]          tools/tile_tune.py: every Pallas step of the train step timed alone under
#                        each candidate tile layout (ARGS e.g. --budget 300), then the step
#                        through the fastest (bench-train, VARIANTS default
#                        P,P-tiles,P with P the gpu preset's) -> tile_tune.json, bench JSON
#   ncu [CONFIG...]      the forward kernel under Nsight Compute, one process per configuration
#                        (default: wgmma wgmma:serial:cl2:r232), NCU_POINTS (4194304) points: the
#                        third launch's speed of light, pipe and warp-stall sections and the
#                        per-pipe instruction rates; Mosaic GPU's PTX, ptxas report and SASS;
#                        the warp-stall samples per SASS instruction (tools/ncu_sass_summary.py)
#                        -> ncu-CONFIG.txt, sass-CONFIG.csv.xz, dump-CONFIG/, fused_probe.jsonl
#
# Every step runs under `timeout` (T seconds, default 540), so a hung compile cannot take the
# job's other outputs with it.
set -u -o pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
DIR=${OUT:-$ROOT/gpu-out}
PACK=
T=${T:-540}
PY=${PY:-python3}

usage() { sed -n '2,/^set -u/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case $1 in
    --out) DIR=$2; shift 2 ;;
    --pack) PACK=1; shift ;;
    --list|-h|--help) usage; exit 0 ;;
    -*) echo "gpu_run.sh: error: unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
[ $# -ge 1 ] || { echo "gpu_run.sh: error: name a job (--list shows them)" >&2; exit 2; }
JOB=$1; shift
JOBS=" tune ncu rate warp info test collect-10k bench-render train-gpu losses precision bench-collect bench-train xla-flags bench-query bench-eval bench-plan bench-damage bench-scaling damage profile probe speed robots depth-check "
case $JOBS in
  *" $JOB "*) ;;
  *) echo "gpu_run.sh: error: unknown job '$JOB' (--list shows the jobs)" >&2; exit 2 ;;
esac
if [ "$JOB" = damage ] && [ $# -lt 1 ]; then
  echo "gpu_run.sh: error: damage needs a scenario (intact, broken-motor, extended-link)" >&2; exit 2
fi

setup() {
  local stamp=/tmp/site/.vsm_jax_setup
  if [ ! -e $stamp ]; then
    local installed=
    if compgen -G ".whl/*.whl" >/dev/null; then
      $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site .whl/*.whl || { echo "gpu_run.sh: error: wheel install failed" >&2; exit 1; }
      installed=1
    fi
    if compgen -G ".gl/*.deb" >/dev/null; then
      for f in .gl/*.deb; do dpkg -x "$f" /; done
      ldconfig
    fi
    mkdir -p /tmp/site
    # only a run that brought the wheels marks the machine set up (one that brought
    # something else, e.g. a part of MuJoCo Warp, leaves the wheels to a later run)
    [ -n "$installed" ] && touch $stamp
  fi
  export PYTHONPATH=/tmp/site:$ROOT${PYTHONPATH:+:$PYTHONPATH}
  export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
  if ! $PY -c "import mujoco" 2>/dev/null; then
    export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  fi
  if ! $PY -c "import mujoco" 2>/dev/null; then
    echo "EGL unavailable: MuJoCo rendering disabled"
    export MUJOCO_GL=disable
  fi
}

# Where this job writes: W (the packed copy goes to DIR/JOB.tgz).
if [ -n "$PACK" ]; then W=/tmp/gpu_run/$JOB; else W=$DIR/$JOB; fi
mkdir -p "$W" "$DIR"
pack() { [ -z "$PACK" ] || tar czf "$DIR/$JOB.tgz" -C "$W" . ; }

# step LOG CMD...: runs CMD under the time limit, output to the terminal and W/LOG (appended),
# without the mujoco-mjx import notices about warp; then packs.
step() {
  local log=$W/$1; shift
  echo "+ $*" | tee -a "$log"
  timeout "$T" "$@" 2>&1 | grep --line-buffered -v "Failed to import .*warp" | tee -a "$log"
  local rc=${PIPESTATUS[0]}
  [ "$rc" = 0 ] || echo "gpu_run.sh: step exited $rc: $*" | tee -a "$log"
  pack
  return 0
}

collect_10k() {  # skipped when an earlier job of the same command has collected it
  [ -e /tmp/data10k/.complete ] && return 0
  step collect.log "$PY" - "$W/collect10k.json" <<'EOF'
import json, os, pathlib, sys, time
from vsm_jax.data import collect
t = time.perf_counter()
batch = int(os.environ.get("BATCH") or 0) or None  # None: the default for the device
collect("/tmp/data10k", poses=10000, width=640, height=480, points=8192, off_points=4096,
        progress=False, batch=batch)
dt = time.perf_counter() - t
backend = json.load(open("/tmp/data10k/meta.json"))["backend"]
print(f"collected 10000 poses at 640x480 in {dt:.1f} s incl. compile and shard writing ({backend})")
json.dump({"poses": 10000, "width": 640, "height": 480, "points": 8192, "off_points": 4096,
           "backend": backend, "batch": batch or "default", "seconds_incl_compile_and_write": dt}, open(sys.argv[1], "w"))
pathlib.Path("/tmp/data10k/.complete").touch()
EOF
}

warp_install() {  # puts tools/warp_bundle.sh's parts together into /tmp/site, once a machine
  local store=/tmp/warp-parts stamp=/tmp/site/.warp_installed d n have sha
  [ -e $stamp ] && return 0
  mkdir -p $store
  for d in .warp/p*/; do
    [ -e "$d"MANIFEST ] || continue
    # parts of another bundle (rebuilt since) replace what the store holds
    if [ -e $store/MANIFEST ] && ! cmp -s "$d"MANIFEST $store/MANIFEST; then rm -f $store/*; fi
    cp -n "$d"bundle.part.* "$d"MANIFEST $store/ 2>/dev/null
  done
  if [ ! -e $store/MANIFEST ]; then
    echo "warp: no parts here (bash tools/warp_bundle.sh, then bring .warp/p0, .warp/p1, ...)"
    return 1
  fi
  n=$(awk '/^parts/{print $2}' $store/MANIFEST)
  sha=$(awk '/^sha256/{print $2}' $store/MANIFEST)
  case $n in ''|*[!0-9]*) echo "warp: $store/MANIFEST names no part count"; rm -f $store/*; return 1 ;; esac
  have=$(ls $store | grep -c '^bundle.part.')
  if [ "$have" -lt "$n" ]; then
    echo "warp: $have of $n parts here ($(ls $store | grep '^bundle.part.' | tr '\n' ' ')); bring the others"
    return 1
  fi
  cat $store/bundle.part.* >/tmp/warp-bundle.tar.xz
  if ! echo "$sha  /tmp/warp-bundle.tar.xz" | sha256sum -c --quiet; then
    echo "warp: the parts do not make the bundle (sha256 differs); bring them again"
    rm -f $store/*
    return 1
  fi
  mkdir -p /tmp/site
  if ! $PY -c "import sys, tarfile
kw = {'filter': 'data'} if hasattr(tarfile, 'data_filter') else {}
tarfile.open(sys.argv[1], 'r:xz').extractall(sys.argv[2], **kw)" /tmp/warp-bundle.tar.xz /tmp/site; then
    echo "warp: unpacking the bundle into /tmp/site failed"
    return 1
  fi
  rm -f /tmp/warp-bundle.tar.xz && touch $stamp
}

collect_small() {  # collect_small DIR POSES: a 640x480 dataset for the accuracy comparisons
  [ -e "$1/.complete" ] && return 0
  step collect.log "$PY" -m experiments.collect --out "$1" --poses "$2" --batch 32 --no-progress \
    && [ -e "$1/meta.json" ] && touch "$1/.complete"
}

machine() {
  { nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null \
      || echo "no NVIDIA GPU"
    $PY -c "import jax; print('jax', jax.__version__, jax.devices())" 2>&1 | grep -v "warp"
    echo "commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
  } > "$W/machine.txt"
  cat "$W/machine.txt"
}

setup
machine
case $JOB in
  info) ;;
  test)
    [ $# -gt 0 ] || set -- tests/test_fused.py tests/test_fieldgrad.py tests/test_model.py -x -q
    step test.log "$PY" -m pytest "$@" ;;
  collect-10k)
    collect_10k ;;
  train-gpu)
    collect_10k
    step train.log "$PY" -m experiments.train --preset gpu --kin-omega0 3 --data /tmp/data10k \
      --out /tmp/run_gpu --steps 22000 --max-minutes 4.3 --eval-poses 20 --no-progress "$@"
    mkdir -p "$W/model"
    cp /tmp/run_gpu/history.json /tmp/run_gpu/heldout_metrics.json "$W"/ 2>/dev/null
    cp /tmp/run_gpu/model/* "$W/model/" 2>/dev/null
    pack ;;
  losses)
    collect_small /tmp/data${POSES:-2000} "${POSES:-2000}"
    for loss in paper metric; do
      step "loss_$loss.log" "$PY" -m experiments.train --preset gpu --matmul-dtype "${MD:-float32}" \
        --grad-impl "${GI:-autodiff}" --loss $loss --data /tmp/data${POSES:-2000} --out /tmp/run_$loss \
        --steps "${STEPS:-9000}" --max-minutes "${MIN:-2}" --eval-poses 20 --no-progress
      cp /tmp/run_$loss/heldout_metrics.json "$W/loss_${loss}_heldout.json" 2>/dev/null
    done
    pack ;;
  precision)
    collect_small /tmp/data${POSES:-1000} "${POSES:-1000}"
    for v in ${RUNS:-autodiff:float32 fused:bfloat16}; do
      IFS=: read -r gi md kf <<<"$v"; tag=${gi}_${md}${kf:+_${kf//,/_}}
      kargs=(); for k in ${kf//,/ }; do kargs+=("--kernel-$k"); done
      step "precision_$tag.log" "$PY" -m experiments.train --preset gpu --kin-omega0 3 \
        --data /tmp/data${POSES:-1000} --out /tmp/run_$tag --grad-impl "$gi" --matmul-dtype "$md" \
        "${kargs[@]}" --steps "${STEPS:-2000}" --eval-poses 20 --no-progress
      cp /tmp/run_$tag/heldout_metrics.json "$W/precision_${tag}_heldout.json" 2>/dev/null
    done
    pack ;;
  bench-collect)
    step bench.log "$PY" -m experiments.bench collect --full --backends analytic,mjx \
      --sizes 320x240,640x480 --poses 64 --out "$W" "$@" ;;
  bench-render)
    step render.log "$PY" -m experiments.bench render --size 640x480 --poses 2048 --batch 32 --out "$W" "$@" ;;
  bench-train)
    step bench.log "$PY" -m experiments.bench train --steps-per-call 5 \
      --variants "${VARIANTS:-autodiff,default,bf16,bf16-pallas}" --out "$W" "$@" ;;
  xla-flags)
    for fl in "" "--xla_gpu_triton_gemm_any=true" "--xla_gpu_enable_triton_gemm=false"; do
      case $fl in "") tag=default ;; *any*) tag=triton-gemm-any ;; *) tag=cublas-only ;; esac
      mkdir -p "$W/$tag"
      step bench.log env XLA_FLAGS="$fl" "$PY" -m experiments.bench train --steps-per-call 5 \
        --variants "${VARIANTS:-autodiff,autodiff-bf16-fastsin}" --out "$W/$tag" "$@"
    done ;;
  bench-query)
    step bench.log "$PY" -m experiments.bench query \
      --variants "${VARIANTS:-default,bf16-fastsin,fused,fused-triton}" --out "$W" "$@" ;;
  bench-eval)
    step bench.log "$PY" -m experiments.bench eval --checkpoint "${CKPT:-assets/pretrained/widowx200}" \
      --grids 128 256 --repeats 3 --out "$W" "$@" ;;
  bench-plan)
    step bench.log "$PY" -m experiments.bench plan --sdf-source model --out "$W" "$@" ;;
  bench-damage)
    step bench.log "$PY" -m experiments.bench damage --size full --repeats 2 --out "$W" "$@" ;;
  bench-scaling)
    step bench.log "$PY" -m experiments.bench scaling --out "$W" "$@" ;;
  damage)
    scen=$1; shift
    step run.log "$PY" -m experiments.damage --scenario "$scen" --size gpu --width 640 --out "$W" "$@" ;;
  profile)
    [ $# -gt 0 ] || set -- train
    step profile.txt "$PY" tools/gpu_profile.py "$@" ;;
  depth-check)
    step depth_check.log "$PY" tools/depth_check.py "$@" --out "$W/depth_check.json" ;;
  robots)
    step robots.log "$PY" tools/gpu_robots.py "$W" "$@"
    (cd "$W" && tar czf models.tgz model-* && rm -rf model-*)
    pack ;;
  warp)
    if ! $PY -c "from mujoco import mjx" >/dev/null 2>&1; then
      echo "warp: mujoco / mujoco-mjx are not installed here; run one with the wheels in .whl first"
    elif warp_install; then
      step render.log "$PY" -m experiments.bench render --size 640x480 --poses 2048 --batch 64 \
        --backends analytic,warp --out "$W" "$@"
      # the collection through Warp beside the closed form, then the 10,000 poses through Warp
      step collect.log "$PY" -m experiments.bench collect --sizes 640x480 --backends analytic,warp \
        --poses 64 --batch 64 --full --full-backend warp --out "$W"
      for f in runs/robots/wx200/wx200_gripper.urdf runs/robots/kinova/jaco_arm.xml; do
        [ -e "$f" ] || { echo "warp: $f is not here (bring runs/robots); skipped"; continue; }
        n=$(basename "$f" | cut -d. -f1)
        mkdir -p "$W/$n"
        step "render_$n.log" "$PY" -m experiments.bench render --robot "$f" --size 160x120 --poses 256 \
          --batch 8 --out "$W/$n"
        # MJX against Warp inside a collection, then 1,000 poses at 640x480 through Warp
        step "collect_$n.log" "$PY" -m experiments.bench collect --robot "$f" --sizes 160x120 \
          --backends mjx,warp --poses 16 --batch 8 --full --full-backend warp --full-poses 1000 \
          --out "$W/$n"
      done
    fi
    pack ;;
  speed)
    step speed.log "$PY" tools/gpu_speed.py "$W" --budget "${BUDGET:-400}" "$@" ;;
  tune)
    step tune.log "$PY" tools/tile_tune.py "$W/tile_tune.json" "$@"
    P=bf16-pallas-fuselast-fuseout-fusecoord
    [ -e "$W/tile_tune.json" ] && step bench.log "$PY" -m experiments.bench train --steps-per-call 5 \
      --variants "${VARIANTS:-$P,$P-tiles,$P}" --tiles "$W/tile_tune.json" --out "$W" ;;
  rate)
    step rate.log "$PY" tools/wgmma_rate.py "$W" "${1:-4000}" ;;
  ncu)
    [ $# -gt 0 ] || set -- wgmma wgmma:serial:cl2:r232
    NCU=$(command -v ncu || ls /usr/local/cuda/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null \
      | sort -V | tail -1)
    [ -n "$NCU" ] || { echo "gpu_run.sh: error: ncu not found" | tee -a "$W/ncu.log"; pack; exit 1; }
    # the per-pipe counters this ncu knows, as percentages of their peaks
    pipes=$("$NCU" --query-metrics 2>/dev/null | awk '{print $1}' \
      | grep -E '^(sm__inst_executed_pipe_[a-z0-9_]+|sm__pipe_[a-z0-9_]+_cycles_active)$' \
      | sed 's/$/.avg.pct_of_peak_sustained_active/' | paste -sd, -)
    for c in "$@"; do
      tag=$(echo "$c" | tr ':,' '-_')
      mkdir -p "$W/dump-$tag"
      # launches: 1 the error check, 2 three poses, 3 the first timed one (profiled). XLA's
      # GEMM autotuning under ncu takes minutes (every trial launch is intercepted): off.
      prof=(env XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_autotune_level=0"
        MOSAIC_GPU_DUMP_TO="$W/dump-$tag"
        MOSAIC_GPU_DUMP_PTX=1 MOSAIC_GPU_DUMP_PTXAS=1 MOSAIC_GPU_DUMP_SASS=1
        "$NCU" --clock-control none -k regex:mosaic_gpu --launch-skip 2 --launch-count 1
        -f -o "$W/report-$tag"
        --section SpeedOfLight --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis
        --section WarpStateStats --section InstructionStats --section SchedulerStats
        --section Occupancy --section LaunchStats --section SourceCounters --print-details all)
      run=("$PY" tools/gpu_fused_probe.py "$W" "$c" "${NCU_POINTS:-4194304}")
      if [ -n "$pipes" ]; then  # the sections and the per-pipe rates in one pass
        log=$W/ncu-$tag.txt
        at=$(($( [ -e "$log" ] && wc -c <"$log" || echo 0) + 1))
        step "ncu-$tag.txt" "${prof[@]}" --metrics "$pipes" "${run[@]}"
        # again without the rates only where ncu refused one of them (this pass's output)
        if tail -c +"$at" "$log" | grep -q "==ERROR==.*[Mm]etric"; then
          step "ncu-$tag.txt" "${prof[@]}" "${run[@]}"
        fi
      else
        step "ncu-$tag.txt" "${prof[@]}" "${run[@]}"
      fi
      if [ -e "$W/report-$tag.ncu-rep" ]; then
        # an exported report is not printed: its sections and metrics, then the warp-stall
        # samples per SASS instruction; the report itself is large
        timeout "$T" "$NCU" --import "$W/report-$tag.ncu-rep" --page details \
          --print-details all >> "$W/ncu-$tag.txt" 2>&1 \
          || echo "gpu_run.sh: the report's sections were not printed" | tee -a "$W/ncu-$tag.txt"
        timeout "$T" "$NCU" --import "$W/report-$tag.ncu-rep" --page source --csv \
          --print-source sass | xz -9 > "$W/sass-$tag.csv.xz" \
          || { echo "gpu_run.sh: no SASS samples for $c" | tee -a "$W/ncu-$tag.txt";
               rm -f "$W/sass-$tag.csv.xz"; }
        rm -f "$W/report-$tag.ncu-rep"
        pack
      fi
    done ;;
  probe)
    [ $# -gt 0 ] || set -- wgmma:5 128:2:8:1:raw xla
    for c in "$@"; do
      if [ -n "${PTXAS:-}" ]; then
        step probe.log env MOSAIC_GPU_DUMP_PTXAS=1 "$PY" tools/gpu_fused_probe.py "$W" "$c"
      else
        step probe.log "$PY" tools/gpu_fused_probe.py "$W" "$c"
      fi
    done ;;
esac
pack
ls -la "$W"
