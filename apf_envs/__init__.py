"""apf-envs: a provably safe multi-arm workspace.

Layers (data flows one way): ``scene`` -> ``dynamics`` -> ``safe_distance`` ->
``shield`` -> ``integrate``; ``safety`` audits against exact geometry; ``paper``
reproduces the paper's Section IV-B experiment.
"""

from .scene import Arm, Obstacle, Scene, paper_scene

__version__ = "0.1.0"
__all__ = ["Arm", "Obstacle", "Scene", "__version__", "paper_scene"]
