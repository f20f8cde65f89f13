"""The RLModule class of ``train/rllib.py``'s policies (imports Ray: load it through ``agents.rllib``)."""

from __future__ import annotations

import math

import torch
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule


def _orthogonal(net: torch.nn.Module, gain: float, last_gain: float | None = None) -> None:
    """Orthogonal weights of gain ``gain`` (the last linear layer: ``last_gain``), zero biases."""
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    for k, layer in enumerate(linears):
        torch.nn.init.orthogonal_(layer.weight, gain=last_gain if last_gain is not None and k == len(linears) - 1
                                  else gain)
        if layer.bias is not None:
            torch.nn.init.zeros_(layer.bias)


class APFPPOTorchRLModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO torch module (separate policy and value MLPs, a Gaussian policy) started as
    SB3's ``ActorCriticPolicy`` starts (train/ppo.py's policy):

    - ``model_config["log_std_init"]``: the free, state-independent log std starts there (train/ppo.py:
      -1, std 0.37; RLlib's default: 0, std 1);
    - ``model_config["sb3_init"]``: SB3's ``ortho_init`` (after PPO2 and "What matters in on-policy RL",
      Andrychowicz et al. 2021): orthogonal hidden layers of gain sqrt(2), the policy's output of
      gain 0.01 (so the untrained policy's mean is ~0: the PD law) and the value's of gain 1, zero biases
      (RLlib's default: torch's uniform init, whose random mean action offsets the PD law by up to
      ~0.5 rad from the first step).
    """

    def setup(self):
        super().setup()
        config = self.model_config if isinstance(self.model_config, dict) else {}
        if config.get("sb3_init", False):
            _orthogonal(self.encoder, math.sqrt(2))
            _orthogonal(self.pi, math.sqrt(2), last_gain=0.01)
            _orthogonal(self.vf, math.sqrt(2), last_gain=1.0)
        init = config.get("log_std_init")
        if init is not None:
            if not hasattr(self.pi, "log_std"):
                raise ValueError("log_std_init needs model_config free_log_std=True (a state-independent log std)")
            with torch.no_grad():
                self.pi.log_std.fill_(float(init))
