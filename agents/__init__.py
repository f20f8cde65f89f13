"""Agents that act on apf-envs scenes: the paper's PD law is the baseline."""

from .pd import PDAgent

__all__ = ["PDAgent"]
