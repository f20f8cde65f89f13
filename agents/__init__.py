"""Agents that act on apf-envs scenes: the paper's PD law is the baseline; ``SB3Agent`` wraps a
policy trained by ``train/`` (the ``train`` extra). Both act through ``action(obs, env)``."""

from .pd import PDAgent
from .sb3 import SB3Agent

__all__ = ["PDAgent", "SB3Agent"]
