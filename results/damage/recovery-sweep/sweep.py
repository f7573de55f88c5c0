import math
import pickle
import sys
import time

import numpy as np

import vsm_jax
from vsm_jax.resilience import damage as D

obs = pickle.load(open("/tmp/dmg/obs.pkl", "rb"))
robot = D.scene_robot("widowx200")
model = vsm_jax.load_pretrained()
dcfg = D.DetectConfig(points=1024)
intact_err = D.summary_error(D.observation_errors(model, obs["intact"], dcfg))
scen = sys.argv[1]
cfg = eval("D.RecoverConfig(" + sys.argv[2] + ")")
tag = sys.argv[3] if len(sys.argv) > 3 else ""
params, frozen = model, ()
if scen == "wrist" and "clamp" in tag:
    j = robot.joint_names.index("wrist_angle")
    params, frozen = D.clamp_params(model, j, math.radians(90.5)), (j,)
t = time.perf_counter()
r = D.recover(
    params, obs[scen + "_new"], obs[scen + "_held"], None, robot, cfg, dcfg, progress=False
)
print(f"{scen} {tag} {sys.argv[2]}")
for c in r["curve"]:
    print(
        "  step %4d t %6.1f held %.2f val %s loss %s distill %s"
        % (
            c["step"],
            c["time_s"],
            c["error_m"] * 1e3,
            "%.2f" % (c["val_error_m"] * 1e3) if "val_error_m" in c else "-",
            "%.1f" % c["loss"] if "loss" in c else "-",
            "%.4f" % c["distill"] if "distill" in c else "-",
        ),
        {
            k: round(v, 4)
            for k, v in c.items()
            if k in ("surface", "normal", "eikonal", "observed", "grad_norm")
        },
    )
print("changed", r["changed_fraction"])
print(
    f"RESULT {scen} {tag} intact {intact_err * 1e3:.2f} selected step {r['selected_step']} held {r['selected_error_m'] * 1e3:.2f} = {r['selected_error_m'] / intact_err:.2f}x final {r['final_error_m'] * 1e3:.2f} time {r['time_s']:.0f}s (eval {r['eval_s']:.0f}s) wall {time.perf_counter() - t:.0f}"
)
tr = obs[scen + "_new"].take(np.array([i for i in range(50) if i not in r["val_poses"]]))
print(
    "TRAIN error start %.2f selected %.2f"
    % (
        D.summary_error(D.observation_errors(params, tr, dcfg)) * 1e3,
        D.summary_error(D.observation_errors(r["params"], tr, dcfg)) * 1e3,
    )
)
