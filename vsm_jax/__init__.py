"""vsm-jax: full-body visual self-models of robots in functional JAX.

params = vsm_jax.load_checkpoint("runs/cpu")          # or vsm_jax.load_pretrained()
d = vsm_jax.query_sdf(params, x, a)                     # metres, radians
vsm_jax.check_query(params, x, a)                       # raises unless x, a are in the model's domain
"""

import contextlib as _contextlib
import io as _io
import os as _os
import sys as _sys

# MuJoCo picks its OpenGL platform once, when imported: a Linux machine with no display
# (servers, CI, containers) renders offscreen through EGL unless the user chose otherwise.
if _sys.platform.startswith("linux") and not (
    _os.environ.get("DISPLAY") or _os.environ.get("WAYLAND_DISPLAY")
):
    _os.environ.setdefault("MUJOCO_GL", "egl")

# mujoco-mjx prints "Failed to import warp / mujoco_warp" when MuJoCo Warp (optional, a GPU
# renderer) is absent: not the user's concern. Import it once here with those lines dropped.
with _contextlib.redirect_stdout(_io.StringIO()) as _out:
    try:
        import mujoco.mjx as _mjx  # noqa: F401
    except ImportError:
        pass
for _line in _out.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line)

from vsm_jax.core.box import SceneBox as SceneBox
from vsm_jax.core.fieldgrad import field_and_grad as field_and_grad
from vsm_jax.core.model import ModelConfig as ModelConfig
from vsm_jax.core.model import check_query as check_query
from vsm_jax.core.model import init_params as init_params
from vsm_jax.core.model import kinematic_features as kinematic_features
from vsm_jax.core.model import query_sdf as query_sdf
from vsm_jax.core.model import query_sdf_checked as query_sdf_checked
from vsm_jax.data.collect import collect as collect
from vsm_jax.data.collect import render_observation as render_observation
from vsm_jax.data.observe import observe_depth as observe_depth
from vsm_jax.data.store import Dataset as Dataset
from vsm_jax.data.store import load_dataset as load_dataset
from vsm_jax.data.store import write_dataset as write_dataset
from vsm_jax.kernels.fused import fused_sdf as fused_sdf
from vsm_jax.robot.cameras import Camera as Camera
from vsm_jax.robot.cameras import backproject as backproject
from vsm_jax.robot.cameras import cameras_from_model as cameras_from_model
from vsm_jax.robot.cameras import depth_normals as depth_normals
from vsm_jax.robot.description import Robot as Robot
from vsm_jax.robot.description import load_robot as load_robot
from vsm_jax.training.checkpoint import load_checkpoint as load_checkpoint
from vsm_jax.training.checkpoint import load_pretrained as load_pretrained
