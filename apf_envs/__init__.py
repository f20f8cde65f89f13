"""apf-envs: a provably safe multi-arm workspace.

Layers, each importing only layers above it (no import cycle: ``tests/test_import_layers.py``):

- ``scene`` (arms, obstacles, limits), then ``kernel`` (the compiled core);
- ``dynamics``, ``safe_distance`` and ``safety`` (the array API over the kernel; ``safety``
  audits against exact geometry);
- ``shield`` (the APF families of eq. (6b)) and ``cbf`` (the CBF-QP filter, a ``Shield``);
- ``integrate`` (the safe integrator), ``braking`` and ``certificate`` (the governor and the
  certificate's premises), ``tasks`` (starts, goals, success and rewards; ``register_task``
  adds one), ``render``;
- ``envs`` (PettingZoo ``planar_arms_v0``, the Gymnasium ids ``apf_envs/PlanarArms-v0`` and
  ``apf_envs/PaperArms-v0``, registered on import, and the vector env).

``pd`` is the paper's PD law (eq. (6a)); ``paper`` reproduces the paper's Section IV-B
experiment.
"""

from . import cbf, planar_arms_v0  # noqa: F401 (cbf registers the "cbf" shield)
from .envs import register_envs
from .scene import Arm, Obstacle, Scene, paper_scene

__version__ = "0.1.0"
__all__ = ["Arm", "Obstacle", "Scene", "__version__", "paper_scene", "planar_arms_v0"]

register_envs()
