"""A browser viewer of a self-model (viser): the learned body at slider-set joint angles
beside the true robot, what the cameras saw, planning and damage, exports.

    from vsm_jax.viewer import serve
    viewer = serve(port=8080)              # the shipped model; serve("runs/cpu") for a run

`views` and `tasks` hold what the panels show as pure functions (tested without a browser);
`app` wires them to viser; `browser` drives the page headless (tests, screenshots).
"""

from vsm_jax.viewer.app import Viewer as Viewer
from vsm_jax.viewer.app import serve as serve
from vsm_jax.viewer.tasks import DamageConfig as DamageConfig
from vsm_jax.viewer.tasks import PlanConfig as PlanConfig
from vsm_jax.viewer.views import ViewConfig as ViewConfig
from vsm_jax.viewer.views import body_view as body_view
from vsm_jax.viewer.views import load_model as load_model
