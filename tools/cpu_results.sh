# Re-runs the CPU results of the README and docs for the shipped model (after a new one
# ships): damage (intact, four broken motors, the extended link by an attached part and by
# fine-tuning), planning (Tasks 1-3, the end-effector head), the paper's from-scratch head
# baseline and the evaluation. One job at a time (a 2-core machine): logs under
# runs/cpu_results/. About an hour.
set -u
PY=${PY:-.venv/bin/python}
L=runs/cpu_results; mkdir -p $L
export MUJOCO_GL=${MUJOCO_GL:-egl}
job() { local name=$1; shift; echo "== $name: $*"; local t=$(date +%s)
  "$PY" "$@" > $L/$name.log 2>&1; echo "   rc $? in $(( $(date +%s) - t )) s"; }
D=results/damage
job ext      -m experiments.damage --size cpu --scenario extended-link --save-model --out $D/extended-link
job extft    -m experiments.damage --size cpu --scenario extended-link --recover-method finetune --out $D/extended-link-finetune
job intact   -m experiments.damage --size cpu --scenario intact --out $D/intact
job wrist90  -m experiments.damage --size cpu --scenario broken-motor --joint wrist_angle --angle 90 --out $D/broken-wrist_angle-90
job elbow30  -m experiments.damage --size cpu --scenario broken-motor --joint elbow --angle 30 --no-recover --out $D/broken-elbow-30
job shoul45  -m experiments.damage --size cpu --scenario broken-motor --joint shoulder --angle -45 --no-recover --out $D/broken-shoulder--45
job waist60  -m experiments.damage --size cpu --scenario broken-motor --joint waist --angle 60 --no-recover --out $D/broken-waist-60
P=results/planning
job any      -m experiments.plan --task touch-any --inits 256 --iters 300 --out $P/touch-any
job ee       -m experiments.plan --task touch-ee --inits 128 --iters 300 --train-ee-head --scratch-from results/pretrained-kw30 --out $P/touch-ee
job scratch  -m experiments.ee_features assets/pretrained/widowx200 results/pretrained-kw30 --scratch-network 30 3 --out runs/cpu_results/ee_features.json
job anypaper -m experiments.plan --task touch-any --objective paper --sphere-points 8 --num-targets 20 --inits 128 --iters 300 --out $P/touch-any-paper
job avoid8   -m experiments.plan --task avoid --inits 128 --iters 300 --goals 8 --time-limit 3 --out $P/avoid
job avoid1   -m experiments.plan --task avoid --inits 128 --iters 300 --out $P/avoid-g1
job avoid8t10 -m experiments.plan --task avoid --inits 128 --iters 300 --goals 8 --time-limit 10 --out $P/avoid-t10
job eval     -m experiments.evaluate --checkpoint assets/pretrained/widowx200 --grid 256 --poses 20 --out runs/eval_pretrained
job evalmc   -m experiments.evaluate --checkpoint assets/pretrained/widowx200 --grid 256 --poses 20 --min-component 0.01 --no-figures --out runs/eval_pretrained_mc001
cp runs/eval_pretrained/results.json results/eval/results_paper_rule.json
cp runs/eval_pretrained_mc001/results.json results/eval/results_min_component_0.01.json
cp runs/eval_pretrained/*.png results/eval/
