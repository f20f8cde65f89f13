"""PettingZoo ``ParallelEnv``: one agent per arm, ``"arm_0"``, ``"arm_1"``, ..., and one per moving body an
agent drives (``apf_envs.moving``, ``motion="agent"``: ``"human_0"``, ... by its name)."""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from . import manual
from .base import RENDER_MODES, _ArmsEnvMixin, check_seed
from .core import ArmsCore, make_config


class PlanarArmsParallelEnv(_ArmsEnvMixin, ParallelEnv):
    metadata = {"render_modes": RENDER_MODES, "name": "planar_arms_v0", "is_parallelizable": True,
                "render_fps": 100.0}

    def __init__(self, **kwargs):
        self._config = make_config(**kwargs)
        self._task = ArmsCore(self._config)
        self._set_metadata()
        self._bodies = list(self._task.body_agents)  # the agent bodies, after the arms
        self.possible_agents = list(self._task.agents) + self._bodies
        self.agents = []
        # The dicts some wrappers (SuperSuit) read; the same objects observation_space(agent) returns.
        self.observation_spaces = {**self._task.observation_spaces, **self._task.body_observation_spaces}
        self.action_spaces = {**self._task.action_spaces, **self._task.body_action_spaces}
        self._rng = None

    # -- spaces ---------------------------------------------------------------
    def _index(self, agent) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}") from None

    def observation_space(self, agent):
        self._index(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent):
        self._index(agent)
        return self.action_spaces[agent]

    @property
    def state_space(self):
        return self._task.state_space

    def observation_layout(self, agent) -> list[tuple[str, int]]:
        """(name, length) blocks of ``agent``'s observation, in order."""
        i = self._index(agent)
        return self._task.observation_layout(i) if i < self._task.n_arms else list(self._task.body_layout)

    def _observe(self, agent) -> np.ndarray:
        i, task = self.possible_agents.index(agent), self._task
        return task.observe(i)[0] if i < task.n_arms else task.observe_body(i - task.n_arms)[0]

    @property
    def max_cycles(self) -> int:
        return self._task.max_cycles

    @max_cycles.setter
    def max_cycles(self, value):
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"max_cycles must be an integer >= 1, got {value!r}")
        self._task.max_cycles = int(value)

    # -- API --------------------------------------------------------------------
    def reset(self, seed=None, options=None):
        """Start an episode. ``seed`` (None or an int >= 0, numpy integers too) seeds the random
        task (and re-seeds on every call where it is given); ``options`` is accepted for API
        compatibility and not used."""
        seed = check_seed(seed)
        if seed is not None or self._rng is None:
            self._rng, _ = seeding.np_random(seed)
        task = self._task
        infos = task.arm_infos(task.reset([self._rng]), 0) + [self._body_info(j) for j in range(len(self._bodies))]
        self.agents = list(self.possible_agents)
        obs = {a: self._observe(a) for a in self.possible_agents}
        if self.render_mode == "human":
            self.render()
        return obs, dict(zip(self.possible_agents, infos))

    def _body_info(self, j: int) -> dict:
        """Agent body j's info: its smallest exact distance to each arm [m] and its speed [m/s]."""
        task = self._task
        k = task.bodies.agents[j]
        return {"arm_distance": task._body_arm_distance()[0, :, k].tolist(),
                "speed": float(np.hypot(*task.bodies.v[0, k]))}

    def step(self, actions):
        """Step every live arm. ``actions``: {agent: (n_i,) array}; every live agent needs one,
        actions for agents already done are ignored, unknown agents raise ``ValueError``."""
        if not self.agents:
            raise RuntimeError("every agent is done; call reset() to start a new episode")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        for agent in actions:
            self._index(agent)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for live agents {missing}")
        task = self._task
        n = task.n_arms
        live = [(i, a) for i, a in enumerate(self.possible_agents[:n]) if a in self.agents]
        flat = np.zeros(self.scene.nq)
        for i, a in live:
            flat[self.scene.arm_slices[i]] = task.check_arm_action(i, actions[a])
        body_actions = None
        if self._bodies:
            body_actions = np.zeros((1, len(self._bodies), 2))
            for j, a in enumerate(self._bodies):
                if a in self.agents:
                    body_actions[0, j] = self._body_action(a, actions[a])
        rewards, terminated, truncated, info = task.step(flat[None], body_actions=body_actions)
        infos = task.arm_infos(info, 0)
        out = ({a: task.observe(i)[0] for i, a in live},
               {a: float(rewards[0, i]) for i, a in live},
               {a: bool(terminated[0, i]) for i, a in live},
               {a: bool(truncated[0, i]) for i, a in live},
               {a: infos[i] for i, a in live})
        arms_live = [a for i, a in live if not task.done[0, i]]
        if self._bodies:  # the bodies' episode lasts as long as the arms': it ends when the last arm's does
            ended = not arms_live
            trunc = ended and bool(truncated[0].any())
            body_r = task.body_rewards(info)[0]
            for j, a in enumerate(self._bodies):
                if a in self.agents:
                    out[0][a], out[1][a] = task.observe_body(j)[0], float(body_r[j])
                    out[2][a], out[3][a], out[4][a] = ended and not trunc, trunc, self._body_info(j)
        self.agents = arms_live + ([a for a in self._bodies if a in self.agents] if arms_live else [])
        if self.render_mode == "human":
            self.render()
        return out

    def _body_action(self, agent, action) -> np.ndarray:
        """An agent body's action as a float array of shape (2,), in [-1, 1] (``apf_envs.moving``)."""
        arr = np.asarray(action)
        if arr.dtype.kind not in "iuf" or arr.shape != (2,):
            raise ValueError(f"action of {agent} must be real numbers of shape (2,) (a velocity command in "
                             f"[-1, 1]^2), got {arr.dtype} of shape {arr.shape}")
        return arr.astype(float)

    def state(self) -> np.ndarray:
        return self._task.state()[0]


PlanarArmsParallelEnv.__doc__ = """Planar multi-arm workspace with an APF shield, one PettingZoo agent per arm.

    ``apf_envs.planar_arms_v0.parallel_env(**kwargs)`` makes one; ``env(**kwargs)`` is its AEC
    form (PettingZoo's ``parallel_to_aec``). Agents ``"arm_0"``, ``"arm_1"``, ... in arm order.
""" + manual.COMMON
