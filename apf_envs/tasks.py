"""Tasks: where episodes start, where they aim, what a step pays and when an arm has succeeded.

The env core (``apf_envs.envs.core.ArmsTask``) simulates; a task object decides the rest,
through one small interface (batch axis first: N envs, ``n_arms`` arms, ``nq`` joints):

- ``cls(scene, config)``: built once per env from the resolved ``Scene`` and the
  ``EnvConfig``; raises ``ValueError`` if the scene lacks what the task needs.
- ``check(core)``: called once the core is built (e.g. refuse an unsafe fixed start).
- ``reset(core, rngs, idx) -> (q0, goal)``: start and goal configurations, each
  (len(idx), nq), of the envs ``idx``, env ``idx[k]`` drawing only from ``rngs[idx[k]]``
  (``core._sample`` draws admissible configurations, ``core.mirror`` reflects them).
- ``success(core, error, speed) -> (N, n_arms) bool``: from each arm's ``||q_i - goal_i||``
  and ``||dq_i||``.
- ``reward(core, action, info, terminated) -> dict``: the four terms ``REWARD_TERMS``, each
  (N, n_arms); the env's reward is their sum.
- ``description``: the task's paragraph of the env manual's Starting State section.

``Task`` holds the default formulas (the manual's Rewards and Episode End sections); the
built-in tasks ``"paper"``, ``"random"`` and ``"crossing"`` subclass it and differ only in
``reset`` (and ``check``). ``register_task(name, cls)`` adds a task; ``TASKS`` is a read-only,
live view of the registry (name -> class), and ``EnvConfig(task=name)`` accepts any name in it.
The registry is per process: register a task before making envs (in every worker process of
an async vector env).
"""

from __future__ import annotations

import numpy as np

from ._registry import Registry

__all__ = ["BUILTIN_TASKS", "REQUIRED_ATTRIBUTES", "REQUIRED_METHODS", "REWARD_TERMS", "TASKS", "CrossingTask",
           "PaperTask", "RandomTask", "Task", "make_task", "register_task", "task_names", "unregister_task"]

REWARD_TERMS = ("reward_error", "reward_effort", "reward_success", "reward_collision")
REQUIRED_METHODS = ("check", "reset", "success", "reward")
REQUIRED_ATTRIBUTES = ("description",)


class Task:
    """The default task formulas; a new task subclasses this and overrides what differs
    (at least ``reset`` and ``description``)."""

    description = ""

    def __init__(self, scene, config):
        self.scene = scene
        self.config = config

    def check(self, core) -> None:
        """Called once ``core`` (the ``ArmsTask``) is built; nothing to check by default."""

    def reset(self, core, rngs, idx) -> tuple[np.ndarray, np.ndarray]:
        """(q0, goal), each (len(idx), nq): the start and goal of envs ``idx``."""
        raise NotImplementedError(f"{type(self).__name__} must define reset(core, rngs, idx)")

    def success(self, core, error, speed) -> np.ndarray:
        """(N, n_arms): ``error < success_tol`` and ``||dq_i|| < success_vel_tol``."""
        return (error < self.config.success_tol) & (speed < self.config.success_vel_tol)

    def reward(self, core, action, info, terminated) -> dict:
        """The four reward terms (N, n_arms) of a step: ``action`` the clipped normalized
        actions (N, nq), ``info`` the step's info arrays (``error``, ``success``, ``cost``, ...),
        ``terminated`` (N, n_arms) the arms whose episode this step ends."""
        c = self.config
        success, collided = info["success"], info["cost"] > 0
        effort = np.add.reduceat(action * action, core._arm_starts, axis=1)
        return {
            "reward_error": -c.error_weight * info["error"],
            "reward_effort": -c.effort_weight * effort,
            # paid once, on the step the success ends the arm's episode
            "reward_success": np.where(terminated & success, c.success_bonus, 0.0),
            # paid on the step a collision ends the episode: with negative step rewards, ending
            # early would otherwise pay (an unshielded learner would learn to crash)
            "reward_collision": np.where(terminated & collided, -c.collision_penalty, 0.0),
        }


class PaperTask(Task):
    """The scene's fixed ``initial`` and ``goals`` (the paper's Section IV-B experiment)."""

    description = ("the scene's ``initial`` configuration at rest and its ``goals`` (for the paper preset, "
                   "DESIGN.md 2b: each arm starts as the mirror image of its goal).")

    def __init__(self, scene, config):
        super().__init__(scene, config)
        if scene.initial is None or scene.goals is None:
            raise ValueError("task='paper' needs a scene with initial and goals configurations; "
                             "pass Scene(initial=..., goals=...) or use task='random'")
        self.q0 = scene.flat(scene.initial, "initial")
        self.goal = scene.flat(scene.goals, "goals")

    def check(self, core) -> None:
        """Refuse an unsafe initial or goal configuration, naming the pair (eq. (10))."""
        core._check_start(self.q0, self.goal)

    def reset(self, core, rngs, idx):
        shape = (len(idx), self.scene.nq)
        return np.broadcast_to(self.q0, shape), np.broadcast_to(self.goal, shape)


class RandomTask(Task):
    """Start, then goal, drawn uniformly and kept only if admissible."""

    description = ("start and goal drawn uniformly from ``[-pi, pi]`` per joint with the env's seed, each "
                   "kept only if every guarded term is at ``D - r >= start_margin`` and no mounted first link "
                   "overlaps its mount.")

    def reset(self, core, rngs, idx):
        q0 = core._sample(rngs, idx)
        return q0, core._sample(rngs, idx)


class CrossingTask(Task):
    """A perturbed scene goal, then a start near its mirror image (deadlock-prone)."""

    description = ("deadlock-prone, for learning: each goal joint drawn uniformly in the scene's goal "
                   "``+- goal_spread``, and the start in the goal's mirror image (each arm reflected about the "
                   "vertical through its base: ``q_1 -> pi - q_1``, ``q_k -> -q_k``) ``+- goal_spread``, each "
                   "kept only if admissible as above; on the paper preset every arm must swing over its "
                   "shoulder, past the other arm, into the shared middle.")

    def __init__(self, scene, config):
        super().__init__(scene, config)
        if scene.goals is None:
            raise ValueError("task='crossing' needs a scene with goals (it perturbs them and starts each arm at "
                             "their mirror image); pass Scene(goals=...) or use task='random'")
        self.goal = scene.flat(scene.goals, "goals")

    def reset(self, core, rngs, idx):
        goal = core._sample(rngs, idx, np.broadcast_to(self.goal, (len(idx), self.scene.nq)))
        return core._sample(rngs, idx, core.mirror(goal)), goal


BUILTIN_TASKS = {"paper": PaperTask, "random": RandomTask, "crossing": CrossingTask}
def _missing(cls) -> list[str]:
    missing = [f"method {m}()" for m in REQUIRED_METHODS if not callable(getattr(cls, m, None))]
    missing += [f"attribute {a}" for a in REQUIRED_ATTRIBUTES if not isinstance(getattr(cls, a, None), str)]
    return missing


def _check_task(name: str, cls: type) -> None:
    missing = _missing(cls)
    if missing:
        raise ValueError(f"task {name!r} ({cls.__qualname__}) lacks {', '.join(missing)}; a task needs methods "
                         f"{REQUIRED_METHODS} and a str description (subclass apf_envs.tasks.Task)")


_TASKS = Registry("task", "cls(scene, config)", _check_task)
TASKS = _TASKS.view  # read-only, live: name -> task class


def register_task(name: str, cls: type) -> type:
    """Register task class ``cls`` as ``EnvConfig(task=name)``; returns ``cls``. Refuses
    (``ValueError``) a name already taken or a class lacking part of the interface (methods
    ``REQUIRED_METHODS``, a str ``description``), naming what is missing."""
    return _TASKS.register(name, cls)


def unregister_task(name: str) -> None:
    """Remove a task added with ``register_task`` (the built-ins stay)."""
    _TASKS.unregister(name)


def task_names() -> tuple[str, ...]:
    """The registered task names, in registration order (the built-ins first)."""
    return _TASKS.names()


def make_task(name: str, scene, config):
    """The task object of registered task ``name`` for ``scene`` and ``config``."""
    if name not in _TASKS:
        raise ValueError(f"task must be one of {task_names()}, got {name!r}")
    return _TASKS[name](scene, config)


for _name, _cls in BUILTIN_TASKS.items():
    _TASKS.register(_name, _cls, builtin=True)
