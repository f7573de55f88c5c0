import pickle
import time

import numpy as np

from vsm_jax.resilience import damage as D
from vsm_jax.robot import description as R

robot = D.scene_robot("widowx200")
seeds = np.random.SeedSequence(0).generate_state(5)
kw = dict(n_points=1024, n_off=1024, method="auto", width=160, height=120)
out = {}
t = time.perf_counter()
out["intact"] = D.observe(D.Intact(), R.sample_qpos(robot, 16, int(seeds[0])), seed=1, **kw)
print("intact", time.perf_counter() - t, flush=True)
for name, scen in [
    ("ext", D.ExtendedLink()),
    ("wrist", D.BrokenMotor("wrist_angle", np.radians(90))),
]:
    out[name + "_held"] = D.observe(scen, R.sample_qpos(robot, 4, int(seeds[2])), seed=3, **kw)
    out[name + "_new"] = D.observe(scen, R.sample_qpos(robot, 50, int(seeds[3])), seed=4, **kw)
    print(name, time.perf_counter() - t, flush=True)
pickle.dump(out, open("/tmp/dmg/obs.pkl", "wb"))
