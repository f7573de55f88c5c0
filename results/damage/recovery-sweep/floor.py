import pickle

from vsm_jax.resilience import damage as D
from vsm_jax.robot import description as R

obs = pickle.load(open("/tmp/dmg/obs.pkl", "rb"))
dcfg = D.DetectConfig(points=1024)
gi = R.make_gt_sdf(D.scene_robot("widowx200"))
ge = R.make_gt_sdf(D.scene_robot("widowx200_extended"))
h = obs["ext_held"]
io = D.observe(D.Intact(), h.commands, n_points=1024, n_off=1024, seed=3, width=160, height=120)
for name, m, o in [
    ("gt_intact on intact16", gi, obs["intact"]),
    ("gt_intact on intact@held", gi, io),
    ("gt_ext on ext_held", ge, h),
    ("gt_intact on ext_held", gi, h),
]:
    e = D.observation_errors(m, o, dcfg)
    print(
        name,
        "summary %.2f mean %.2f off %.2f"
        % (D.summary_error(e) * 1e3, e["mean"].mean() * 1e3, e["off"].mean() * 1e3),
    )
