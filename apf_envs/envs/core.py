"""The one task implementation behind every env: configuration, reset, step, observation,
reward, cost and the per-step safety audit.

``ArmsTask`` drives one ``Simulator`` (the physics, shield and integrator of the core) and
turns its state into what the PettingZoo and Gymnasium envs hand out. The envs only adapt
its per-arm results to their API; nothing here is re-typed there.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from ..integrate import CONTROL_MODES, DEFAULT_CTRL_DT, DEFAULT_INTEGRATOR, SCHEMES, Simulator
from ..safety import certified_floor, pair_distance
from ..scene import Scene, paper_scene
from ..shield import APFShield

__all__ = ["DQ_OBS_MAX", "ERR_OBS_MAX", "EnvConfig", "ArmsTask", "make_config"]

SCENES = {"paper": paper_scene}
TASKS = ("paper", "random")
SHIELDS = ("apf", "spheres", None)
OUT_OF_RANGE = ("clip", "error")
ARM_TERMINATION = ("each", "together")
RENDER_MODES = ("human", "rgb_array")
# Observation bounds: joint velocities and joint errors are clipped to these in the
# observation (never in the state the simulator integrates).
DQ_OBS_MAX = 50.0  # rad/s
ERR_OBS_MAX = 2 * math.pi  # rad
_SAMPLE_BATCH = 256
_SAMPLE_TRIES = 40  # batches


@dataclass(frozen=True)
class EnvConfig:
    """Every keyword argument of the envs, with its default (the only place defaults live).

    The env manual's "Arguments" table documents these; a test checks the two agree.
    """

    scene: str | Scene = "paper"
    base_separation: float | None = None
    task: str = "paper"
    control: str = "impedance"
    shield: str | None = "apf"
    ctrl_dt: float = DEFAULT_CTRL_DT
    sim_dt: float | None = None
    integrator: str = DEFAULT_INTEGRATOR
    max_cycles: int = 1500
    render_mode: str | None = None
    target_range: float = math.pi
    tau_max: float = 10.0
    out_of_range: str = "clip"
    error_weight: float = 1.0
    effort_weight: float = 0.01
    success_bonus: float = 10.0
    success_tol: float = 0.1
    success_vel_tol: float = 0.1
    arm_termination: str = "each"
    start_margin: float = 0.05
    exact_audit: bool = True
    render_overlay: bool = True
    render_width: int = 720
    render_height: int = 480

    def __post_init__(self):
        def choice(name, options):
            v = getattr(self, name)
            if not any(v is o or (o is not None and isinstance(v, str) and v == o) for o in options):
                raise ValueError(f"{name} must be one of {options}, got {v!r}")

        def number(name, low=0.0, strict=True, allow_none=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            ok = ok and math.isfinite(v) and (v > low if strict else v >= low)
            if not ok:
                bound = f"> {low:g}" if strict else f">= {low:g}"
                raise ValueError(f"{name} must be a finite number {bound}, got {v!r}")

        if not (isinstance(self.scene, Scene) or (isinstance(self.scene, str) and self.scene in SCENES)):
            raise ValueError(f"scene must be a Scene or one of {tuple(SCENES)}, got {self.scene!r}")
        if self.base_separation is not None and self.scene != "paper":
            raise ValueError("base_separation applies to scene='paper' only (it sets the preset's base distance)")
        number("base_separation", allow_none=True)
        choice("task", TASKS)
        choice("control", CONTROL_MODES)
        choice("shield", SHIELDS)
        choice("out_of_range", OUT_OF_RANGE)
        choice("arm_termination", ARM_TERMINATION)
        choice("render_mode", RENDER_MODES + (None,))
        choice("integrator", SCHEMES)
        number("sim_dt", allow_none=True)
        for name in ("ctrl_dt", "target_range", "tau_max", "success_tol", "success_vel_tol"):
            number(name)
        for name in ("error_weight", "effort_weight", "success_bonus", "start_margin"):
            number(name, strict=False)
        for name in ("max_cycles", "render_width", "render_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("exact_audit", "render_overlay"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")


def make_config(**kwargs) -> EnvConfig:
    """An ``EnvConfig`` from env keyword arguments; an unknown name is a TypeError listing the
    accepted ones (a typo must not silently fall back to a default)."""
    names = [f.name for f in dataclasses.fields(EnvConfig)]
    unknown = sorted(set(kwargs) - set(names))
    if unknown:
        raise TypeError(f"unknown keyword argument(s) {unknown}; accepted: {names}")
    return EnvConfig(**kwargs)


def _resolve_scene(config: EnvConfig) -> Scene:
    if isinstance(config.scene, Scene):
        scene = config.scene
    elif config.base_separation is not None:
        scene = SCENES[config.scene](base_separation=config.base_separation)
    else:
        scene = SCENES[config.scene]()
    if config.control == "impedance" and (scene.stiffness is None or scene.damping is None):
        raise ValueError("control='impedance' needs a scene with stiffness and damping gains "
                         "(Scene(stiffness=..., damping=...)); or use control='torque'")
    if config.task == "paper" and (scene.initial is None or scene.goals is None):
        raise ValueError("task='paper' needs a scene with initial and goals configurations; "
                         "pass Scene(initial=..., goals=...) or use task='random'")
    return scene


class ArmsTask:
    """One scene under one shield, stepped one control period at a time, for every arm.

    Actions are normalized, one (n_i,) array per arm in [-1, 1]: in impedance mode the joint
    target is ``goal + target_range * a`` [rad] (a = 0 is the paper's PD law), in torque mode
    the policy torque is ``tau_max * a`` [N m]. An arm whose episode has ended is driven by
    the hold action a = 0 until every arm is done.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        self.scene = _resolve_scene(config)
        scene = self.scene
        self.sim = Simulator(scene, shield=config.shield, control=config.control,
                             ctrl_dt=config.ctrl_dt, sim_dt=config.sim_dt, integrator=config.integrator)
        self.max_cycles = config.max_cycles
        self.n_arms = len(scene.arms)
        self.agents = tuple(f"arm_{i}" for i in range(self.n_arms))
        self._slices = scene.arm_slices
        self._audit = APFShield(scene)  # eq. (10) clearance of the scene pairs, whatever shield acts
        pairs = scene.pairs()
        owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
        self._pairs = pairs
        self._sizes = scene.body_sizes()
        self._pair_mask = [(owner[pairs[:, 0]] == i) | (owner[pairs[:, 1]] == i) for i in range(self.n_arms)]
        shield = self.sim.shield
        terms = shield.pair_bodies if shield is not None else pairs
        self._term_mask = [(owner[terms[:, 0]] == i) | (owner[terms[:, 1]] == i) for i in range(self.n_arms)]
        self._term_names = shield.pair_name if shield is not None else scene.pair_name
        # Bodies each arm can meet: the other side of its pairs, its own links excluded.
        self._others = []
        for i in range(self.n_arms):
            mine = pairs[self._pair_mask[i]]
            other = np.where(owner[mine[:, 0]] == i, mine[:, 1], mine[:, 0])
            self._others.append(np.unique(other[owner[other] != i]))
        self._mount_pairs = self._mount_pair_list()
        self._build_spaces()
        if config.task == "paper":
            self._check_start(scene.flat(scene.initial, "initial"), scene.flat(scene.goals, "goals"))
        self.goal = None
        self._feat = None
        self.done = np.zeros(self.n_arms, dtype=bool)
        self.cycles = 0
        self.V_bar = 0.0

    # -- spaces ---------------------------------------------------------------
    def _position_bound(self, i: int) -> float:
        """A bound on |x|, |y| of every body centre relative to arm i's base [m]."""
        base = np.asarray(self.scene.arms[i].base)
        reach = [np.linalg.norm(np.asarray(a.base) - base) + sum(a.lengths) for a in self.scene.arms]
        far = [np.linalg.norm(np.asarray(o.center) - base) for o in self.scene.obstacles]
        return float(max(reach + far)) + 1.0

    def _own_bounds(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        high = np.concatenate([np.ones(2 * n), np.full(n, DQ_OBS_MAX), np.ones(2 * n), np.full(n, ERR_OBS_MAX)])
        return -high, high

    def _build_spaces(self):
        self.observation_spaces, self.action_spaces = {}, {}
        for i, (agent, arm) in enumerate(zip(self.agents, self.scene.arms)):
            low, high = self._own_bounds(arm.dof)
            R = self._position_bound(i)
            pose = np.tile([R, R, 1.0, 1.0], len(self._others[i]))
            clear = np.ones(int(self._pair_mask[i].sum()))
            high = np.concatenate([high, pose, clear])
            low = np.concatenate([low, -pose, -clear])
            self.observation_spaces[agent] = spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                                        dtype=np.float32)
            self.action_spaces[agent] = spaces.Box(-1.0, 1.0, shape=(arm.dof,), dtype=np.float32)
        own = [self._own_bounds(arm.dof) for arm in self.scene.arms]
        P = len(self._pairs)
        high = np.concatenate([h for _, h in own] + [np.ones(P)])
        self.state_space = spaces.Box(-high.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    def observation_layout(self, i: int) -> list[tuple[str, int]]:
        """(name, length) blocks of arm i's observation, in order (the manual's table, live)."""
        n = self.scene.arms[i].dof
        names = self.scene.body_names()
        blocks = [("sin_q", n), ("cos_q", n), ("dq", n), ("sin_goal", n), ("cos_goal", n), ("error", n)]
        blocks += [(f"pose[{names[b]}]", 4) for b in self._others[i]]
        blocks += [(f"clearance[{self.scene.pair_name(p)}]", 1) for p in self._pairs[self._pair_mask[i]]]
        return blocks

    # -- reset ----------------------------------------------------------------
    def _mount_pair_list(self) -> np.ndarray:
        """(k, 2) body pairs the shield does not guard but a sampled start must not overlap:
        an arm's first link and the obstacle it stands on."""
        out, first = [], 0
        for arm in self.scene.arms:
            if arm.mount is not None:
                out.append((first, self.scene.n_links + arm.mount))
            first += arm.dof
        return np.asarray(out, dtype=np.intp).reshape(-1, 2)

    def _exact(self, kins, pairs) -> np.ndarray:
        return pair_distance(*self._audit.body_poses(kins), self._sizes, pairs)

    def _admissible(self, q) -> np.ndarray:
        """(...,) whether configurations q (..., nq) keep every guarded term at D - r >=
        start_margin and every mounted first link off its mount."""
        kins = self._audit.kinematics(q)
        margin = self.config.start_margin
        ok = np.all(self._audit.clearance(kins)[0] >= margin, axis=-1)
        if self.sim.shield is not None and not isinstance(self.sim.shield, APFShield):
            ok &= np.all(self.sim.shield.evaluate(kins).gap >= margin, axis=-1)
        if len(self._mount_pairs):
            ok &= np.all(self._exact(kins, self._mount_pairs) > 0, axis=-1)
        return ok

    def _check_start(self, q0, goal):
        """Refuse a task whose start (or goal) is unsafe, naming the pair."""
        self.sim.reset(q0)  # raises ValueError naming the pair if any guarded D - r <= 0
        for what, q in (("initial", q0), ("goal", goal)):
            gap = self._audit.clearance(self._audit.kinematics(q))[0]
            if gap.size and not np.min(gap) > 0:
                k = int(np.argmin(gap))
                raise ValueError(f"the {what} configuration is unsafe: pair {self.scene.pair_name(k)} has "
                                 f"D - r = {gap[k]:.6g} m (eq. (10)); it must be > 0 for every pair")

    def _sample(self, rng: np.random.Generator) -> np.ndarray:
        for _ in range(_SAMPLE_TRIES):
            q = rng.uniform(-math.pi, math.pi, size=(_SAMPLE_BATCH, self.scene.nq))
            good = np.flatnonzero(self._admissible(q))
            if len(good):
                return q[good[0]]
        raise RuntimeError(
            f"no admissible configuration in {_SAMPLE_TRIES * _SAMPLE_BATCH} uniform samples "
            f"(start_margin = {self.config.start_margin} m): the scene is too crowded; "
            "spread the bases (base_separation) or lower start_margin")

    def reset(self, rng: np.random.Generator):
        if self.config.task == "paper":
            q0 = self.scene.flat(self.scene.initial, "initial")
            self.goal = self.scene.flat(self.scene.goals, "goals")
        else:
            q0, self.goal = self._sample(rng), self._sample(rng)
        self.sim.reset(q0)
        self.done[:] = False
        self.cycles = 0
        sh = self.sim.current_terms.shield
        self.V_bar = float(sh.potential) if sh is not None else 0.0  # every V <= W at t = 0
        self._feat = None
        return self._infos(np.zeros(self.n_arms, dtype=bool), None)

    # -- actions ----------------------------------------------------------------
    def check_action(self, i: int, action) -> tuple[np.ndarray, bool]:
        """Validate arm i's normalized action: shape (n_i,), real numbers, finite; then clip it
        to [-1, 1] (``out_of_range="clip"``, reported in info) or refuse it (``"error"``)."""
        n, agent = self.scene.arms[i].dof, self.agents[i]
        arr = np.asarray(action)
        if arr.dtype.kind not in "iuf":  # not bool, complex, str or object
            raise ValueError(f"action of {agent} must be real numbers (a float array of shape ({n},)), "
                             f"got dtype {arr.dtype}")
        if arr.shape != (n,):
            raise ValueError(f"action of {agent} must have shape ({n},), got {arr.shape}")
        arr = arr.astype(float)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action of {agent} must be finite (no NaN or inf), got {arr.tolist()}")
        outside = bool(np.any(np.abs(arr) > 1.0))
        if outside and self.config.out_of_range == "error":
            raise ValueError(f"action of {agent} must lie in [-1, 1] (out_of_range='error'), got {arr.tolist()}")
        return np.clip(arr, -1.0, 1.0), outside

    def command(self, a: np.ndarray) -> np.ndarray:
        """The simulator action of a flat normalized action (nq,): joint targets [rad] or torques [N m]."""
        if self.config.control == "impedance":
            return self.goal + self.config.target_range * a
        return self.config.tau_max * a

    def to_action(self, command) -> np.ndarray:
        """The flat normalized action (nq,) that commands ``command`` (the inverse of ``command``)."""
        command = np.asarray(command, dtype=float)
        if self.config.control == "impedance":
            return (command - self.goal) / self.config.target_range
        return command / self.config.tau_max

    # -- step -------------------------------------------------------------------
    def step(self, actions: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """One control period. ``actions``: one entry per arm, a normalized (n_i,) action or
        None (a done arm: hold action). Returns rewards, terminated, truncated (n_arms,) and one
        info dict per arm (see the manual)."""
        if self.goal is None:
            raise RuntimeError("call reset() before step()")
        live = ~self.done
        a = np.zeros(self.scene.nq)
        clipped = np.zeros(self.n_arms, dtype=bool)
        for i, (act, s) in enumerate(zip(actions, self._slices)):
            if live[i] and act is not None:
                a[s], clipped[i] = self.check_action(i, act)
            elif live[i]:
                raise ValueError(f"{self.agents[i]} is live and needs an action, got None")
        cmd = self.command(a)
        if self.sim.shield is not None:
            self.V_bar = max(self.V_bar, self.sim.energy_bound(cmd))
        step = self.sim.step(cmd)
        self._feat = None
        self.cycles += 1
        infos = self._infos(clipped, step)
        c = self.config
        success = np.array([info["success"] for info in infos])
        collided = np.array([info["cost"] > 0 for info in infos])
        if c.arm_termination == "together":  # one team episode: all succeed, or any collision ends it
            terminated = np.full(self.n_arms, success.all() or collided.any())
        else:
            terminated = success | collided
        terminated &= live
        truncated = live & ~terminated & (self.cycles >= self.max_cycles)
        self.done |= terminated | truncated
        rewards = np.zeros(self.n_arms)
        for i, (info, s) in enumerate(zip(infos, self._slices)):
            info["reward_error"] = -c.error_weight * info["error"]
            info["reward_effort"] = -c.effort_weight * float(a[s] @ a[s])
            # paid once, on the step the success ends the arm's episode
            info["reward_success"] = c.success_bonus if terminated[i] and success[i] else 0.0
            rewards[i] = info["reward_error"] + info["reward_effort"] + info["reward_success"]
        return np.where(live, rewards, 0.0), terminated, truncated, infos

    # -- observation, state, info -----------------------------------------------
    def _features(self):
        """Quantities every output needs at the current state, computed once per step."""
        if self._feat is not None:
            return self._feat
        terms = self.sim.current_terms
        q, dq = self.sim.q, self.sim.dq
        if isinstance(self.sim.shield, APFShield):
            gap = terms.shield.gap  # the acting shield already computed exactly this
        else:
            gap = self._audit.clearance(terms.kins)[0]
        centers, angles = self._audit.body_poses(terms.kins)
        feats = {"q": q, "dq": dq, "gap": gap, "centers": centers, "angles": angles, "terms": terms,
                 "clear": np.clip(gap / self.scene.rho, -1.0, 1.0)}
        self._feat = feats
        return feats

    def _own(self, f, i):
        s = self._slices[i]
        q, dq, g = f["q"][s], f["dq"][s], self.goal[s]
        return [np.sin(q), np.cos(q), np.clip(dq, -DQ_OBS_MAX, DQ_OBS_MAX), np.sin(g), np.cos(g),
                np.clip(q - g, -ERR_OBS_MAX, ERR_OBS_MAX)]

    def observe(self, i: int) -> np.ndarray:
        """Arm i's observation, float32 (see ``observation_layout``)."""
        f = self._features()
        others = self._others[i]
        rel = f["centers"][others] - np.asarray(self.scene.arms[i].base)
        phi = f["angles"][others]
        pose = np.column_stack((rel, np.sin(phi), np.cos(phi))).ravel()
        parts = self._own(f, i) + [pose, f["clear"][self._pair_mask[i]]]
        return np.concatenate(parts).astype(np.float32)

    def state(self) -> np.ndarray:
        """The global state, float32: every arm's own block, then every scene pair's clearance."""
        f = self._features()
        parts = [p for i in range(self.n_arms) for p in self._own(f, i)] + [f["clear"]]
        return np.concatenate(parts).astype(np.float32)

    def _infos(self, clipped, step) -> list[dict]:
        f = self._features()
        c, sim = self.config, self.sim
        sh = f["terms"].shield
        gap = sh.gap if sh is not None else f["gap"]
        floor = certified_floor(sh.r, self.scene.rho, self.V_bar) if sh is not None else None
        exact = self._exact(f["terms"].kins, self._pairs) if c.exact_audit else None
        infos = []
        for i, s in enumerate(self._slices):
            m = self._term_mask[i]
            k = int(np.flatnonzero(m)[np.argmin(gap[m])]) if m.any() else None
            clearance = float(gap[k]) if k is not None else math.inf
            err = f["q"][s] - self.goal[s]
            error, speed = float(np.linalg.norm(err)), float(np.linalg.norm(f["dq"][s]))
            info = {
                "error": error,
                "success": bool(error < c.success_tol and speed < c.success_vel_tol),
                "clearance": clearance,
                "closest_pair": self._term_names(k) if k is not None else "",
            }
            cost = clearance <= 0
            if exact is not None:
                mine = exact[self._pair_mask[i]]
                info["exact_clearance"] = float(mine.min()) if mine.size else math.inf
                cost = cost or info["exact_clearance"] <= 0
            info["cost"] = float(cost)
            if floor is not None and m.any():
                info["certified_floor"] = float(floor[m].min())
                info["certificate_holds"] = bool(np.all(gap[m] >= floor[m]))
            else:
                info["certified_floor"] = -math.inf  # no shield: nothing is certified
                info["certificate_holds"] = True
            peak = float(step.peak_shield_torque[i]) if step is not None else (
                float(np.linalg.norm(sh.torque[s])) if sh is not None else 0.0)
            info["shield_torque"] = peak
            info["shield_active"] = peak > 0
            info["action_clipped"] = bool(clipped[i])
            if step is not None:
                info["integrator_steps"] = step.steps
                info["rejected_steps"] = step.rejected
            info["t"] = sim.t
            infos.append(info)
        return infos

    # -- read-only views ----------------------------------------------------------
    def joint_angles(self) -> list[np.ndarray]:
        """One (n_i,) array of joint angles [rad] per arm, in arm order (copies)."""
        return [self.sim.q[s] for s in self._slices]

    def joint_velocities(self) -> list[np.ndarray]:
        """One (n_i,) array of joint velocities [rad/s] per arm, in arm order (copies)."""
        return [self.sim.dq[s] for s in self._slices]

    def goals(self) -> list[np.ndarray]:
        """One (n_i,) array of goal joint angles [rad] per arm, in arm order (copies)."""
        return [self.goal[s].copy() for s in self._slices]

    def render_inputs(self):
        """(q, goal, gap, exact) for the renderer: the current configuration, the goals, and the
        eq. (10) clearance and exact distance of every scene pair."""
        f = self._features()
        exact = self._exact(f["terms"].kins, self._pairs)
        return f["q"], self.goal, f["gap"], exact
