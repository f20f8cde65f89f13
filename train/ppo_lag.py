"""PPO-Lagrangian: a constrained-RL peer of the shield. One centralized policy, trained
UNSHIELDED on the same env as ``train/ppo.py``, maximizes the return subject to a budget on
the expected episode cost (the env's ``info["cost"]``: 1.0 on a colliding step).

    python -m train.ppo_lag --cost-budget 0.0 --total-timesteps 3000000

The design is OmniSafe's PPOLag (Ray, Achiam and Amodei 2019, "Benchmarking Safe Exploration in
Deep Reinforcement Learning"), built on SB3's ``PPO`` (files of github.com/PKU-Alignment/omnisafe
at commit 15603dd):

- a separate cost critic ``V_c`` (its own MLP and Adam), trained as the reward critic is, on
  GAE cost returns (``omnisafe/algorithms/on_policy/base/policy_gradient.py``,
  ``_update_cost_critic``); the cost GAE uses the reward's ``gamma`` and ``gae_lambda``
  (``configs/on-policy/PPOLag.yaml``: ``cost_gamma = gamma``, ``lam_c = lam``);
- a Lagrange multiplier ``lambda >= 0`` updated once per rollout, before the policy update, by
  Adam on ``-lambda (J_c - budget)`` with ``J_c`` the mean cost of the last 100 finished
  episodes, then clamped at 0 (``omnisafe/common/lagrange.py``; ``ppo_lag.py``, ``_update``;
  the window is ``logger_cfgs.window_lens``); ``lambda_lr = 0.035`` and ``lambda_init = 0.001``
  are PPOLag.yaml's;
- the policy's advantage ``(A_r - lambda A_c) / (1 + lambda)`` (``ppo_lag.py``,
  ``_compute_adv_surrogate``), with ``A_r`` standardized and ``A_c`` centred over the rollout
  (``omnisafe/common/buffer/onpolicy_buffer.py``, ``get``), in place of SB3's per-minibatch
  normalization.

``--multiplier pid`` is the PID-Lagrangian peer instead (Stooke, Achiam and Abbeel 2020,
"Responsive Safety in Reinforcement Learning by PID Lagrangian Methods", Algorithm 2; OmniSafe's
CPPOPID, ``omnisafe/common/pid_lagrange.py``, with ``configs/on-policy/CPPOPID.yaml``'s gains):
``PIDMultiplier``. Its runs are recorded as algo ``ppo_pid_lag``.

Everything else (the reward, collision_penalty included; the network, rollout and PPO
hyperparameters) is ``train/ppo.py``'s, so only the constraint differs from the ``ppo_none`` row.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th
import tyro
from stable_baselines3 import PPO
from torch import nn

from train import ppo
from train.common import train

ALGO = "ppo_lag"
MULTIPLIERS = {"gradient": ALGO, "pid": "ppo_pid_lag"}  # --multiplier -> the algo name a run records


@dataclass(frozen=True)
class PIDGains:
    """The PID-Lagrangian's settings (OmniSafe CPPOPID.yaml): gains on the error J_c - budget, the
    derivative's delay [rollouts] and the moving averages of the proportional and derivative terms."""

    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    d_delay: int = 10
    alpha_p: float = 0.95
    alpha_d: float = 0.95

    def check(self) -> None:
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ValueError(f"pid_{name} must be a finite number >= 0, got {v!r}")
        for name in ("alpha_p", "alpha_d"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1):
                raise ValueError(f"pid_{name} must be a number in [0, 1), got {v!r}")
        if isinstance(self.d_delay, bool) or not isinstance(self.d_delay, int) or self.d_delay < 1:
            raise ValueError(f"pid_d_delay must be an integer >= 1 [rollouts], got {self.d_delay!r}")


@dataclass
class Args(ppo.Args):
    shield: str = "none"
    """the safety shield under the policy: "none" (the constrained-RL peer is unshielded) or a registered shield"""
    cost_budget: float = 0.0
    """allowed expected cost per episode [colliding steps; an episode ends at its first, or with --on-contact stop
    goes on and sums every one: Safety-Gymnasium's budgets, e.g. 0 and 25]"""
    lambda_lr: float = 0.035
    """Adam step size of the Lagrange multiplier (OmniSafe PPOLag.yaml)"""
    lambda_init: float = 0.001
    """initial Lagrange multiplier (OmniSafe PPOLag.yaml)"""
    cost_window: int = 100
    """finished episodes whose mean cost drives the multiplier (OmniSafe logger_cfgs.window_lens)"""
    snapshot_every: int = 0
    """rollouts between snapshots of the model to run_dir/snapshot.zip, so a run stopped early keeps a policy
    (0: none; learning is unchanged)"""
    multiplier: str = "gradient"
    """how the Lagrange multiplier follows the episode cost: "gradient" (PPO-Lagrangian, Adam on -lambda (J_c - d))
    or "pid" (PID-Lagrangian, Stooke et al. 2020)"""
    pid_kp: float = 0.1
    """--multiplier pid: proportional gain (OmniSafe CPPOPID.yaml)"""
    pid_ki: float = 0.01
    """--multiplier pid: integral gain"""
    pid_kd: float = 0.01
    """--multiplier pid: derivative gain"""
    pid_d_delay: int = 10
    """--multiplier pid: rollouts back that the derivative compares the cost's average with"""
    pid_alpha_p: float = 0.95
    """--multiplier pid: moving-average factor of the proportional term"""
    pid_alpha_d: float = 0.95
    """--multiplier pid: moving-average factor of the cost the derivative reads"""

    def pid_gains(self) -> PIDGains:
        return PIDGains(self.pid_kp, self.pid_ki, self.pid_kd, self.pid_d_delay, self.pid_alpha_p, self.pid_alpha_d)


def check_lagrange(cost_budget: float, lambda_lr: float, lambda_init: float, cost_window: int,
                   snapshot_every: int = 0) -> None:
    """``ValueError`` naming the bad setting and what is accepted."""
    for name, value in (("cost_budget", cost_budget), ("lambda_init", lambda_init)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if not (isinstance(lambda_lr, (int, float)) and math.isfinite(lambda_lr) and lambda_lr > 0):
        raise ValueError(f"lambda_lr must be a finite number > 0, got {lambda_lr!r}")
    if isinstance(cost_window, bool) or not isinstance(cost_window, int) or cost_window < 1:
        raise ValueError(f"cost_window must be an integer >= 1, got {cost_window!r}")
    if isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int) or snapshot_every < 0:
        raise ValueError(f"snapshot_every must be an integer >= 0 (0: no snapshots), got {snapshot_every!r}")


def gae(rewards, values, episode_starts, last_values, dones, gamma: float, lam: float):
    """GAE (Schulman et al. 2016) over a rollout of shape (n_steps, n_envs), as SB3's
    ``RolloutBuffer.compute_returns_and_advantage`` computes it for the reward; returns
    ``(advantages, returns = advantages + values)``. ``episode_starts[t]``: step t began an
    episode; ``dones``: the last step ended one (then ``last_values`` is not bootstrapped)."""
    rewards, values = np.asarray(rewards, np.float32), np.asarray(values, np.float32)
    advantages = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1], np.float32)
    for t in reversed(range(len(rewards))):
        if t == len(rewards) - 1:
            non_terminal, next_values = 1.0 - np.asarray(dones, np.float32), np.asarray(last_values, np.float32)
        else:
            non_terminal, next_values = 1.0 - np.asarray(episode_starts[t + 1], np.float32), values[t + 1]
        delta = rewards[t] + gamma * next_values * non_terminal - values[t]
        last = delta + gamma * lam * non_terminal * last
        advantages[t] = last
    return advantages, advantages + values


class LagrangeMultiplier(nn.Module):
    """``lambda >= 0`` and its optimizer (OmniSafe ``Lagrange``): each ``update(J_c)`` is one
    Adam step on ``-lambda (J_c - budget)``, then the clamp at 0."""

    def __init__(self, init: float, lr: float):
        super().__init__()
        self.value = nn.Parameter(th.as_tensor(float(max(init, 0.0))))
        self.optimizer = th.optim.Adam([self.value], lr=lr)

    def update(self, mean_ep_cost: float, budget: float) -> None:
        self.optimizer.zero_grad()
        loss = -self.value * (mean_ep_cost - budget)
        loss.backward()
        self.optimizer.step()
        self.value.data.clamp_(min=0.0)


class PIDMultiplier(nn.Module):
    """The PID-Lagrangian's ``lambda >= 0`` (Stooke et al. 2020, Algorithm 2, as OmniSafe's
    ``PIDLagrangian.pid_update`` computes it): with e = J_c - budget at each rollout,
    I <- max(0, I + k_i e) (starting at ``init``), P <- alpha_p P + (1 - alpha_p) e,
    C <- alpha_d C + (1 - alpha_d) J_c, D = max(0, C - C_{d_delay rollouts ago}) (0 before any),
    lambda = max(0, k_p P + I + k_d D). No upper clamp: the combined advantage divides by
    1 + lambda (OmniSafe's ``sum_norm``). Its state is buffers, saved with the model."""

    def __init__(self, init: float, gains: PIDGains):
        super().__init__()
        gains.check()
        self.gains = gains
        for name, value in (("value", 0.0), ("pid_i", float(max(init, 0.0))), ("delta_p", 0.0), ("cost_d", 0.0)):
            self.register_buffer(name, th.tensor(value, dtype=th.float64))
        self.register_buffer("history", th.zeros(gains.d_delay, dtype=th.float64))  # C of past rollouts, oldest first
        self.register_buffer("filled", th.tensor(1))

    def update(self, mean_ep_cost: float, budget: float) -> None:
        g, delta = self.gains, float(mean_ep_cost) - float(budget)
        self.pid_i.fill_(max(0.0, float(self.pid_i) + g.ki * delta))
        self.delta_p.mul_(g.alpha_p).add_((1.0 - g.alpha_p) * delta)
        self.cost_d.mul_(g.alpha_d).add_((1.0 - g.alpha_d) * float(mean_ep_cost))
        pid_d = max(0.0, float(self.cost_d) - float(self.history[0]))
        self.value.fill_(max(0.0, g.kp * float(self.delta_p) + float(self.pid_i) + g.kd * pid_d))
        n = int(self.filled)
        if n < g.d_delay:
            self.history[n] = self.cost_d
            self.filled += 1
        else:
            self.history.copy_(th.cat([self.history[1:], self.cost_d.reshape(1)]))


class CostCritic(nn.Module):
    """``V_c(s)``: an MLP with the policy's hidden layers and activation, and its own Adam."""

    def __init__(self, obs_dim: int, net_arch, activation_fn, lr: float):
        super().__init__()
        layers, width = [], obs_dim
        for hidden in net_arch:
            layers += [nn.Linear(width, hidden), activation_fn()]
            width = hidden
        self.net = nn.Sequential(*layers, nn.Linear(width, 1))
        self.optimizer = th.optim.Adam(self.parameters(), lr=lr)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.net(obs).squeeze(-1)


class PPOLag(PPO):
    """SB3's PPO with a cost critic and a Lagrange multiplier (OmniSafe PPOLag, see the module
    docstring). ``cost_budget`` [cost per episode], ``lambda_lr``, ``lambda_init`` and
    ``cost_window`` [episodes]; the rest are PPO's arguments. ``normalize_advantage`` is taken
    over: the rollout's combined advantage is already scaled.

    Per-step costs are read from the vector env's infos (``info["cost"]``) in
    ``_update_info_buffer``, which ``collect_rollouts`` calls once per step before the step is
    stored; a time-limit truncation adds ``gamma V_c(terminal obs)``, as SB3 does for the reward.
    The multiplier, the cost critic and their optimizers are saved in ``model.zip``.
    """

    def __init__(self, *args, cost_budget: float = 0.0, lambda_lr: float = 0.035, lambda_init: float = 0.001,
                 cost_window: int = 100, snapshot_every: int = 0, pid: PIDGains | None = None, **kwargs):
        check_lagrange(cost_budget, lambda_lr, lambda_init, cost_window, snapshot_every)
        if pid is not None:
            pid.check()
        self.pid = pid  # None: the gradient multiplier (PPO-Lagrangian); PIDGains: the PID-Lagrangian
        self.cost_budget, self.lambda_lr, self.lambda_init = float(cost_budget), float(lambda_lr), float(lambda_init)
        self.cost_window, self.snapshot_every, self.rollouts = cost_window, snapshot_every, 0
        self.ep_cost_buffer: deque = deque(maxlen=cost_window)
        super().__init__(*args, **kwargs)
        self.normalize_advantage = False

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim = int(np.prod(self.observation_space.shape))
        lr = self.lr_schedule(1.0)
        self.cost_critic = CostCritic(obs_dim, self.policy.net_arch["vf"] if isinstance(self.policy.net_arch, dict)
                                      else self.policy.net_arch, self.policy.activation_fn, lr).to(self.device)
        self.lagrange = (LagrangeMultiplier(self.lambda_init, self.lambda_lr) if self.pid is None
                         else PIDMultiplier(self.lambda_init, self.pid)).to(self.device)
        self._step_costs = np.zeros((self.n_steps, self.n_envs), np.float32)
        self._running_cost = np.zeros(self.n_envs)
        if not isinstance(self.ep_cost_buffer, deque):  # loaded: the window as saved
            self.ep_cost_buffer = deque(self.ep_cost_buffer, maxlen=self.cost_window)

    @property
    def lagrangian_multiplier(self) -> float:
        return float(self.lagrange.value.detach())

    def _cost_values(self, obs) -> np.ndarray:
        with th.no_grad():
            obs = th.as_tensor(np.asarray(obs, np.float32), device=self.device)
            return self.cost_critic(obs.reshape(-1, self.cost_critic.net[0].in_features)).cpu().numpy()

    def _update_info_buffer(self, infos, dones=None) -> None:
        super()._update_info_buffer(infos, dones)
        costs = np.array([float(info["cost"]) for info in infos], np.float32)
        self._running_cost += costs
        for k, info in enumerate(infos):
            if dones is None or not dones[k]:
                continue
            self.ep_cost_buffer.append(float(self._running_cost[k]))
            self._running_cost[k] = 0.0
            if info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                costs[k] += self.gamma * self._cost_values(info["terminal_observation"][None])[0]
        self._step_costs[self.rollout_buffer.pos] = costs

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps: int) -> bool:
        """PPO's rollout, then (OmniSafe order) the multiplier's update from the episode costs,
        the cost GAE, and the combined advantage in ``rollout_buffer.advantages``."""
        if not super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps):
            return False
        if self.ep_cost_buffer:
            mean_ep_cost = float(np.mean(self.ep_cost_buffer))
            self.lagrange.update(mean_ep_cost, self.cost_budget)
            self.logger.record("lagrange/ep_cost_mean", mean_ep_cost)
        self.logger.record("lagrange/multiplier", self.lagrangian_multiplier)
        buf = rollout_buffer
        cost_values = self._cost_values(buf.observations).reshape(buf.buffer_size, buf.n_envs)
        adv_c, self._cost_returns = gae(self._step_costs, cost_values, buf.episode_starts,
                                        self._cost_values(self._last_obs), self._last_episode_starts,
                                        self.gamma, self.gae_lambda)
        buf.advantages = combined_advantage(buf.advantages, adv_c, self.lagrangian_multiplier)
        self.logger.record("lagrange/cost_value_mean", float(cost_values.mean()))
        return True

    def train(self) -> None:
        """The cost critic's regression on the cost returns (the reward critic's epochs,
        minibatches, loss and gradient clip), then PPO's update."""
        self.policy.set_training_mode(True)
        obs = th.as_tensor(self.rollout_buffer.observations.reshape(-1, self.cost_critic.net[0].in_features),
                           device=self.device)
        targets = th.as_tensor(self._cost_returns.reshape(-1), device=self.device)
        losses = []
        for _ in range(self.n_epochs):
            for idx in th.randperm(len(obs), device=self.device).split(self.batch_size):
                loss = nn.functional.mse_loss(self.cost_critic(obs[idx]), targets[idx])
                self.cost_critic.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.cost_critic.parameters(), self.max_grad_norm)
                self.cost_critic.optimizer.step()
                losses.append(loss.item())
        self.logger.record("train/cost_value_loss", float(np.mean(losses)))
        super().train()
        self.rollouts += 1
        if self.snapshot_every and self.rollouts % self.snapshot_every == 0 and self.logger.get_dir():
            self.save(Path(self.logger.get_dir()) / "snapshot.zip")

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, other = super()._get_torch_save_params()
        optimizer = ["lagrange.optimizer"] if self.pid is None else []  # the PID multiplier has none
        return state_dicts + ["cost_critic", "cost_critic.optimizer", "lagrange"] + optimizer, other

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["cost_critic", "lagrange", "_step_costs", "_cost_returns",
                                                  "_running_cost"]


def combined_advantage(adv_r, adv_c, multiplier: float) -> np.ndarray:
    """OmniSafe's ``(A_r - lambda A_c) / (1 + lambda)``, with ``A_r`` standardized and ``A_c``
    centred over the whole rollout first (``OnPolicyBuffer.get``)."""
    adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
    adv_c = adv_c - adv_c.mean()
    return ((adv_r - multiplier * adv_c) / (1.0 + multiplier)).astype(np.float32)


def build_model(env, args: Args) -> PPOLag:
    """PPOLag with ``train/ppo.py``'s hyperparameters and ``args``' constraint on ``env``."""
    return PPOLag("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                  learning_rate=args.learning_rate, gamma=args.gamma, gae_lambda=args.gae_lambda,
                  clip_range=args.clip_range, ent_coef=args.ent_coef, seed=args.seed, device="cpu",
                  policy_kwargs=dict(log_std_init=args.log_std_init, net_arch=list(args.net_arch)), verbose=1,
                  cost_budget=args.cost_budget, lambda_lr=args.lambda_lr, lambda_init=args.lambda_init,
                  cost_window=args.cost_window, snapshot_every=args.snapshot_every,
                  pid=args.pid_gains() if args.multiplier == "pid" else None)


def main(args: Args) -> dict:
    """Train, save ``model.zip`` (with the multiplier), ``args.json``, ``safety.json`` and the
    logs (``progress.csv``: ``lagrange/multiplier`` per rollout) in the run dir; returns the
    safety summary."""
    check_lagrange(args.cost_budget, args.lambda_lr, args.lambda_init, args.cost_window, args.snapshot_every)
    if args.multiplier not in MULTIPLIERS:
        raise ValueError(f"multiplier must be one of {tuple(MULTIPLIERS)}, got {args.multiplier!r}")
    if args.multiplier == "pid":
        args.pid_gains().check()
    return train(MULTIPLIERS[args.multiplier], args, ppo.make_env, lambda env: build_model(env, args))


if __name__ == "__main__":
    main(tyro.cli(Args))
