"""The native Gymnasium vector env: N copies of ``PlanarArmsEnv`` stepped in one batched call
of the same core (``ArmsCore`` over one ``VecSimulator``, the compiled kernel)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .base import SEED_ACCEPTED, check_seed
from .core import ArmsCore, make_config

_MODES = {m.value: m for m in AutoresetMode}


def _autoreset_mode(mode) -> AutoresetMode:
    if isinstance(mode, AutoresetMode):
        return mode
    if isinstance(mode, str) and mode in _MODES:
        return _MODES[mode]
    raise ValueError(f"autoreset_mode must be a gymnasium.vector.AutoresetMode or one of {list(_MODES)}, "
                     f"got {mode!r}")


def _zeroed(v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """v with the entries outside mask zeroed (None for object arrays), as SyncVectorEnv leaves them."""
    return np.where(mask, v, None if v.dtype == object else np.zeros((), v.dtype)).astype(v.dtype)


def _fields(values: dict, mask: np.ndarray) -> dict:
    """A Gymnasium vector info: every (N,) array with its ``_key`` mask (entries outside the
    mask zeroed, as ``SyncVectorEnv`` leaves them), nested dicts recursively; no key at all
    where the mask is empty."""
    if not mask.any():
        return {}
    full = bool(mask.all())
    out = {}
    for key, v in values.items():
        if isinstance(v, dict):
            out[key] = _fields(v, mask)
        elif full:
            out[key] = np.array(v)
        else:
            v = np.asarray(v)
            out[key] = _zeroed(v, mask)
        out[f"_{key}"] = mask.copy()
    return out


def _restrict(vinfo: dict, mask: np.ndarray) -> dict:
    """A vector info restricted to the envs in mask (keys no env in mask has are dropped)."""
    out = {}
    for key, v in vinfo.items():
        if key.startswith("_"):
            continue
        m = vinfo[f"_{key}"] & mask
        if not m.any():
            continue
        if isinstance(v, dict):
            out[key] = _restrict(v, mask)
        else:
            out[key] = _zeroed(v, m)
        out[f"_{key}"] = m
    return out


def _merge(a: dict, b: dict) -> dict:
    """Two vector infos over disjoint env masks, as one."""
    out = dict(a)
    for key, v in b.items():
        if key.startswith("_"):
            continue
        if key not in a:
            out[key], out[f"_{key}"] = v, b[f"_{key}"]
        elif isinstance(v, dict):
            out[key], out[f"_{key}"] = _merge(a[key], v), a[f"_{key}"] | b[f"_{key}"]
        else:
            out[key] = np.where(b[f"_{key}"], v, a[key]).astype(v.dtype)
            out[f"_{key}"] = a[f"_{key}"] | b[f"_{key}"]
    return out


class PlanarArmsVectorEnv(VectorEnv):
    """``num_envs`` envs of ``apf_envs/PlanarArms-v0`` stepped together by the compiled core.

    ``gym.make_vec("apf_envs/PlanarArms-v0", num_envs=N, vectorization_mode="vector_entry_point",
    **kwargs)`` (or this class directly). Every env behaves exactly as
    ``gym.make("apf_envs/PlanarArms-v0", **kwargs)`` does (same observation, action, reward,
    termination, truncation at ``max_episode_steps``, info keys combined over arms and per arm
    under ``info["arms"]``), and N single envs seeded ``seed + i`` give the same trajectories
    for the same actions. Infos are Gymnasium vector infos: every key an (N,) array with its
    ``_key`` mask.

    ``autoreset_mode`` (``metadata["autoreset_mode"]``):

    - ``NEXT_STEP`` (default, Gymnasium's): the step after an env terminates or truncates
      resets it instead of stepping it: its observation is the new episode's first, its reward
      0, its terminated and truncated False, its info the reset info; its action is ignored.
    - ``SAME_STEP`` (what SB3 expects; ``apf_envs.envs.sb3``): an env that ends is reset in the
      same step; the observation is the new episode's first, ``info["final_obs"]`` and
      ``info["final_info"]`` (with ``_final_obs``, ``_final_info`` masks) hold the ended
      episode's last, and the top-level info of that env is its reset info.
    - ``DISABLED``: nothing is reset for you; ``reset(options={"reset_mask": mask})`` resets
      the envs in ``mask``, and stepping an env whose episode has ended raises.

    Seeding follows ``SyncVectorEnv``: ``reset(seed=s)`` seeds env i with ``s + i``, a list
    seeds each env, None keeps each env's generator (fresh entropy the first time); a seed is
    an int >= 0 (a numpy integer too, not a bool), and a list is checked whole before any env
    is seeded. Render
    mode ``"rgb_array"`` returns a tuple of N frames. Arguments: those of ``PlanarArmsEnv``
    (its manual), plus ``num_envs``, ``autoreset_mode`` and ``max_episode_steps`` (the
    registered time limit, 1500; None: only ``max_cycles``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100.0, "autoreset_mode": AutoresetMode.NEXT_STEP}
    _renderer = None  # also for an env whose __init__ refused its arguments (close() runs on it)

    def __init__(self, num_envs: int = 1, autoreset_mode=AutoresetMode.NEXT_STEP, max_episode_steps: int | None = None,
                 **kwargs):
        if kwargs.get("render_mode") == "human":
            raise ValueError("the vector env renders render_mode='rgb_array' (a tuple of frames) or None, "
                             "not 'human'; use gym.make for a window")
        if max_episode_steps is not None and not (
                isinstance(max_episode_steps, (int, np.integer)) and not isinstance(max_episode_steps, bool)
                and max_episode_steps >= 1):
            raise ValueError(f"max_episode_steps must be None or an integer >= 1, got {max_episode_steps!r}")
        self._config = make_config(**kwargs)
        self._task = ArmsCore(self._config, num_envs=num_envs)
        task = self._task
        self.num_envs = task.num_envs
        self.max_episode_steps = max_episode_steps
        mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": mode, "render_fps": 1.0 / self._config.ctrl_dt,
                         "cost_budget": task.constraint.cost_budget}
        self.render_mode = self._config.render_mode
        nq = task.scene.nq
        self.single_observation_space = task.state_space
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(nq,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs = [None] * self.num_envs
        self._ended = np.zeros(self.num_envs, dtype=bool)  # episode over, not yet reset
        self._renderer = None

    @property
    def scene(self):
        """The ``apf_envs.Scene`` every env simulates (frozen)."""
        return self._task.scene

    @property
    def config(self):
        """Every keyword argument in effect (frozen)."""
        return self._config

    @property
    def dt(self) -> float:
        """Simulated seconds per env step of each env [s]: ``ctrl_dt``."""
        return self._config.ctrl_dt

    @property
    def pair_names(self) -> tuple[str, ...]:
        """The names of the acting shield's terms, indexed by ``info["closest_pair_index"]``."""
        return self._task.pair_names

    def pair_name(self, index) -> str:
        """The name of term ``index`` (an entry of ``info["closest_pair_index"]``; ``""`` for -1)."""
        return self._task.pair_name(index)

    @property
    def constraint(self):
        """The safety constraint each env declares (``apf_envs.envs.SafetyConstraint``)."""
        return self._task.constraint

    @property
    def cost_budget(self) -> float:
        """The default per-episode budget on each env's summed ``cost`` (0: no contact)."""
        return self._task.constraint.cost_budget

    @property
    def autoreset_mode(self) -> AutoresetMode:
        return self.metadata["autoreset_mode"]

    # -- info -----------------------------------------------------------------
    def _vector_info(self, info: dict, mask: np.ndarray) -> dict:
        task = self._task
        values = dict(task.combined_info(info))
        arms = {}
        for i, agent in enumerate(task.agents):
            arm = {}
            for key, v in info.items():
                if key in task.ENV_KEYS:
                    arm[key] = v
                else:
                    arm[key] = v[:, i]
            arms[agent] = arm
        values["arms"] = arms
        return _fields(values, mask)

    # -- API ----------------------------------------------------------------------
    def _seeds(self, seed) -> list:
        """``reset``'s seed as one seed (None or an int) per env, every entry checked before any
        env is seeded: None, an int s >= 0 (env i gets s + i; numpy integers too, not a bool),
        or a list (tuple, array) of ``num_envs`` entries, each None or an int >= 0."""
        N = self.num_envs
        accepted = (f"seed must be None, an int >= 0 (env i gets seed + i) or a list of {N} entries (one per env), "
                    "each None or an int >= 0")
        if seed is None:
            return [None] * N
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            if seed < 0:
                raise ValueError(f"{accepted}; got {seed!r}, a negative number")
            return [int(seed) + i for i in range(N)]
        if not isinstance(seed, (list, tuple, np.ndarray)):
            raise ValueError(f"{accepted}; got {seed!r} ({type(seed).__name__})")
        seeds = list(np.asarray(seed, dtype=object).reshape(-1)) if isinstance(seed, np.ndarray) else list(seed)
        if len(seeds) != N or (isinstance(seed, np.ndarray) and seed.ndim != 1):
            raise ValueError(f"{accepted}; got {len(seeds)} entries: {seed!r}")
        for i, s in enumerate(seeds):
            try:
                seeds[i] = check_seed(s, f"seed[{i}]")
            except ValueError:
                raise ValueError(f"{accepted}; seed[{i}] must be {SEED_ACCEPTED}, got {s!r} (no env was "
                                 "re-seeded)") from None
        return seeds

    def _seed(self, seed, mask):
        seeds = self._seeds(seed)  # the whole list checked first: a bad entry changes nothing
        for b in np.flatnonzero(mask):
            if seeds[b] is not None or self._rngs[b] is None:
                self._rngs[b], _ = seeding.np_random(seeds[b])

    def reset(self, *, seed=None, options=None):
        """Reset every env (or those in ``options["reset_mask"]``); returns (obs (N, obs_dim),
        info). Other ``options`` are accepted and not used, as by the single env."""
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (self.num_envs,) or mask.dtype != bool:
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                                 f"got {mask.dtype} {mask.shape}")
        self._seed(seed, mask)
        info = self._task.reset(self._rngs, mask)
        self._ended &= ~mask
        return self._task.state(), self._vector_info(info, mask)

    def step(self, actions):
        """Step every env with actions (N, nq) in [-1, 1] (see the class docstring for what
        happens to envs whose episode has ended)."""
        task, N, nq = self._task, self.num_envs, self.scene.nq
        arr = np.asarray(actions)
        if arr.shape != (N, nq):
            raise ValueError(f"actions must have shape ({N}, {nq}) (num_envs, every arm's joints), got {arr.shape}")
        if arr.dtype.kind not in "iuf":
            raise ValueError(f"actions must be real numbers (a float array of shape ({N}, {nq})), "
                             f"got dtype {arr.dtype}")
        mode = self.autoreset_mode
        resetting = self._ended.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(N, dtype=bool)
        if mode == AutoresetMode.DISABLED and self._ended.any():
            b = int(np.flatnonzero(self._ended)[0])
            raise RuntimeError(f"env {b}'s episode has ended and autoreset_mode is DISABLED; reset it with "
                               "reset(options={'reset_mask': mask})")
        stepping = ~resetting
        rewards, terminated, truncated, info = task.step(arr, stepping)
        own_trunc = truncated.any(axis=1)
        term = stepping & task.done.all(axis=1) & ~own_trunc  # as PlanarArmsEnv.step
        trunc = own_trunc.copy()
        if self.max_episode_steps is not None:  # what gym.make's TimeLimit adds
            trunc |= stepping & (task.cycles >= self.max_episode_steps)
        reward = rewards.sum(axis=1)
        vinfo = self._vector_info(info, stepping)
        ended = term | trunc
        if mode == AutoresetMode.NEXT_STEP and resetting.any():
            reset_info = task.reset(self._rngs, resetting)
            vinfo = _merge(vinfo, self._vector_info(reset_info, resetting))
        obs = task.state()
        if mode == AutoresetMode.SAME_STEP and ended.any():
            final_obs = np.empty(N, dtype=object)
            for b in np.flatnonzero(ended):
                final_obs[b] = obs[b].copy()
            reset_info = self._vector_info(task.reset(self._rngs, ended), ended)
            top = _merge(_restrict(vinfo, ~ended), reset_info)
            top["final_obs"], top["_final_obs"] = final_obs, ended.copy()
            top["final_info"], top["_final_info"] = _restrict(vinfo, ended), ended.copy()
            vinfo, obs = top, task.state()
        self._ended = np.zeros(N, dtype=bool) if mode == AutoresetMode.SAME_STEP else ended
        return obs, np.where(stepping, reward, 0.0), term, trunc & ~resetting, vinfo

    def render(self):
        """A tuple of N frames (H, W, 3) uint8 in render mode ``"rgb_array"``; None otherwise."""
        if self.render_mode is None:
            gym.logger.warn("You are calling render() without a render mode; pass render_mode='rgb_array'.")
            return None
        from ..render import Renderer, nearest_overlay

        c = self._config
        if self._renderer is None:
            self._renderer = Renderer(self.scene, render_mode="rgb_array", width=c.render_width,
                                      height=c.render_height, fps=self.metadata["render_fps"])
        frames = []
        for b in range(self.num_envs):
            q, goal, gap, exact = self._task.render_inputs(b)
            world = self._task.world_scene(b)
            overlay = nearest_overlay(world, q, gap, exact) if c.render_overlay and len(gap) else None
            frames.append(self._renderer.frame(q, goals=goal, overlay=overlay, world=world,
                                               caption=f"env {b}   t = {self._task.sim.t[b]:.2f} s"))
        return tuple(frames)

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class PaperArmsVectorEnv(PlanarArmsVectorEnv):
    """``gym.make_vec("apf_envs/PaperArms-v0", ...)``: the paper's scene and task, fixed."""

    def __init__(self, num_envs: int = 1, **kwargs):
        fixed = sorted({"scene", "task", "base_separation"} & set(kwargs))
        if fixed:
            raise TypeError(f"PaperArms-v0 fixes {fixed}; use apf_envs/PlanarArms-v0 to change them")
        super().__init__(num_envs=num_envs, scene="paper", task="paper", **kwargs)
