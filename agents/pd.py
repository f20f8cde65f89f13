"""The paper's PD law, eq. (6a): re-exported from ``apf_envs.pd``, where it lives (the library
uses it and never imports ``agents``)."""

from apf_envs.pd import MODES, PDAgent

__all__ = ["MODES", "PDAgent"]
