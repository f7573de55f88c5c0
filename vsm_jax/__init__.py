"""vsm-jax: full-body visual self-models of robots in functional JAX.

    params = vsm_jax.load_checkpoint("runs/default")      # or vsm_jax.load_pretrained()
    d = vsm_jax.query_sdf(params, x, a)                     # metres, radians
"""

from vsm_jax.model import (
    ModelConfig as ModelConfig,
    init_params as init_params,
    kinematic_features as kinematic_features,
    query_sdf as query_sdf,
)
from vsm_jax.robot import Robot as Robot, load_robot as load_robot
from vsm_jax.cameras import (
    Camera as Camera,
    backproject as backproject,
    cameras_from_model as cameras_from_model,
    depth_normals as depth_normals,
)
from vsm_jax.data import (
    Dataset as Dataset,
    collect as collect,
    load_dataset as load_dataset,
    observe_depth as observe_depth,
    render_observation as render_observation,
    write_dataset as write_dataset,
)


def load_checkpoint(path):
    """Loads the `params` pytree that `query_sdf` takes from a training run directory, one of
    its step directories, or an exported model directory."""
    from vsm_jax.checkpoint import load_checkpoint as _load

    return _load(path)


def load_pretrained(robot: str = "widowx200"):
    """The self-model shipped with the package (assets/pretrained/<robot>/)."""
    from vsm_jax.checkpoint import load_pretrained as _load

    return _load(robot)
