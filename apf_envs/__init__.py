"""apf-envs: a provably safe multi-arm workspace.

Layers (data flows one way): ``scene`` -> ``dynamics`` -> ``safe_distance`` ->
``shield`` -> ``integrate`` -> ``envs`` (PettingZoo ``planar_arms_v0`` and the Gymnasium
ids ``apf_envs/PlanarArms-v0``, ``apf_envs/PaperArms-v0``, registered on import) ->
``render``; ``tasks`` (starts, goals, success and rewards; ``register_task`` adds one) is
what the envs ask of an episode; ``safety`` audits against exact geometry; ``pd`` is the
paper's PD law (eq. (6a)); ``paper`` reproduces the paper's Section IV-B experiment.
"""

from . import planar_arms_v0
from .envs import register_envs
from .scene import Arm, Obstacle, Scene, paper_scene

__version__ = "0.1.0"
__all__ = ["Arm", "Obstacle", "Scene", "__version__", "paper_scene", "planar_arms_v0"]

register_envs()
