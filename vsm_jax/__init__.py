"""vsm-jax: full-body visual self-models of robots in functional JAX.

params = vsm_jax.load_checkpoint("runs/default")      # or vsm_jax.load_pretrained()
d = vsm_jax.query_sdf(params, x, a)                     # metres, radians
"""

from vsm_jax.cameras import Camera as Camera
from vsm_jax.cameras import backproject as backproject
from vsm_jax.cameras import cameras_from_model as cameras_from_model
from vsm_jax.cameras import depth_normals as depth_normals
from vsm_jax.data import Dataset as Dataset
from vsm_jax.data import collect as collect
from vsm_jax.data import load_dataset as load_dataset
from vsm_jax.data import observe_depth as observe_depth
from vsm_jax.data import render_observation as render_observation
from vsm_jax.data import write_dataset as write_dataset
from vsm_jax.fieldgrad import field_and_grad as field_and_grad
from vsm_jax.fused import fused_sdf as fused_sdf
from vsm_jax.model import ModelConfig as ModelConfig
from vsm_jax.model import init_params as init_params
from vsm_jax.model import kinematic_features as kinematic_features
from vsm_jax.model import query_sdf as query_sdf
from vsm_jax.robot import Robot as Robot
from vsm_jax.robot import load_robot as load_robot


def load_checkpoint(path):
    """Loads the `params` pytree that `query_sdf` takes from a training run directory, one of
    its step directories, or an exported model directory."""
    from vsm_jax.checkpoint import load_checkpoint as _load

    return _load(path)


def load_pretrained(robot: str = "widowx200"):
    """The self-model shipped with the package (assets/pretrained/<robot>/)."""
    from vsm_jax.checkpoint import load_pretrained as _load

    return _load(robot)
