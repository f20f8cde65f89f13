"""Agents that act on apf-envs scenes: the paper's PD law is the baseline; ``SB3Agent`` wraps a
policy trained by ``train/`` with stable-baselines3 (the ``train`` extra), ``RLlibAgent`` one trained
by ``train/rllib.py`` (the ``rllib`` extra; ``agents.rllib``, imported on use). All act through
``action(obs, env)``; ``load_agent`` picks the one a run directory needs."""

import json
from pathlib import Path

from .pd import PDAgent
from .sb3 import SB3Agent

__all__ = ["PDAgent", "RLlibAgent", "SB3Agent", "load_agent"]


def __getattr__(name):
    if name == "RLlibAgent":  # imported on use: it needs Ray only when asked for
        from .rllib import RLlibAgent

        return RLlibAgent
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_agent(path, deterministic: bool = True):
    """The trained policy at ``path`` (a run directory of ``train/``, or a file or checkpoint in it):
    ``RLlibAgent`` where its ``args.json`` says ``"framework": "rllib"``, else ``SB3Agent``."""
    path = Path(path)
    for run_dir in (path, path.parent, path.parent.parent):
        record = run_dir / "args.json"
        if record.is_file():
            if json.loads(record.read_text()).get("framework") == "rllib":
                from .rllib import RLlibAgent

                return RLlibAgent(path, deterministic=deterministic)
            break
    return SB3Agent(path, deterministic=deterministic)
