import pickle

import numpy as np

import vsm_jax
from vsm_jax.resilience import damage as D

obs = pickle.load(open("/tmp/dmg/obs.pkl", "rb"))
model = vsm_jax.load_pretrained()
dcfg = D.DetectConfig(points=1024)
h = obs["ext_held"]
io = D.observe(D.Intact(), h.commands, n_points=1024, n_off=1024, seed=3, width=160, height=120)
for name, o in [
    ("intact16", obs["intact"]),
    ("ext_held", h),
    ("intact@held", io),
    ("wrist_held", obs["wrist_held"]),
    ("ext_new", obs["ext_new"]),
    ("wrist_new", obs["wrist_new"]),
]:
    e = D.observation_errors(model, o, dcfg)
    print(
        name,
        "summary %.2f mean %.2f off %.2f"
        % (D.summary_error(e) * 1e3, e["mean"].mean() * 1e3, e["off"].mean() * 1e3),
        "per-pose",
        np.round((e["mean"] + e["off"]) * 1e3, 2),
    )
