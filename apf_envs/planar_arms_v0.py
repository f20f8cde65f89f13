"""PettingZoo module of the planar multi-arm env (the manual: ``PlanarArmsParallelEnv``).

``parallel_env(**kwargs)`` and ``raw_env(**kwargs)``: the native ``ParallelEnv``;
``env(**kwargs)``: its AEC form through PettingZoo's own ``parallel_to_aec``.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from .envs.parallel import PlanarArmsParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]


def raw_env(**kwargs) -> PlanarArmsParallelEnv:
    """The native ``ParallelEnv`` (see ``PlanarArmsParallelEnv`` for every argument)."""
    return PlanarArmsParallelEnv(**kwargs)


parallel_env = raw_env


def env(**kwargs):
    """The AEC form: ``parallel_to_aec(parallel_env(**kwargs))`` (order-enforcing wrapper included)."""
    return parallel_to_aec(raw_env(**kwargs))
