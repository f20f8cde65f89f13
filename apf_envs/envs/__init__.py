"""The envs: one env core (``core.ArmsCore``, batched) behind a PettingZoo
``ParallelEnv``, Gymnasium envs and the native Gymnasium vector env; ``register_envs``
registers the Gymnasium ids (with their vector entry points)."""

from .core import ArmsCore, ArmsTask, EnvConfig, SafetyConstraint, make_config
from .gym_env import PaperArmsEnv, PlanarArmsEnv
from .parallel import PlanarArmsParallelEnv
from .vector import PaperArmsVectorEnv, PlanarArmsVectorEnv

__all__ = ["ArmsCore", "ArmsTask", "EnvConfig", "PaperArmsEnv", "PaperArmsVectorEnv", "PlanarArmsEnv",
           "PlanarArmsParallelEnv", "PlanarArmsVectorEnv", "SafetyConstraint", "make_config", "register_envs"]

ENV_IDS = ("apf_envs/PlanarArms-v0", "apf_envs/PaperArms-v0")


def register_envs() -> None:
    """Register ``apf_envs/PlanarArms-v0`` and ``apf_envs/PaperArms-v0`` (idempotent)."""
    import gymnasium as gym

    from .core import EnvConfig

    steps = EnvConfig.max_cycles
    for env_id, entry in zip(ENV_IDS, ("PlanarArms", "PaperArms")):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"apf_envs.envs.gym_env:{entry}Env",
                         vector_entry_point=f"apf_envs.envs.vector:{entry}VectorEnv", max_episode_steps=steps)
