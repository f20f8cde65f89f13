"""Tasks: where episodes start, where they aim, what a step pays and when an arm has succeeded.

The env core (``apf_envs.envs.core.ArmsCore``) simulates; a task object decides the rest,
through one small interface (batch axis first: N envs, ``n_arms`` arms, ``nq`` joints):

- ``cls(scene, config)``: built once per env from the resolved ``Scene`` and the
  ``EnvConfig``; raises ``ValueError`` if the scene lacks what the task needs.
- ``check(core)``: called once the core is built (e.g. refuse an unsafe fixed start).
- ``reset(core, rngs, idx) -> (q0, goal)``: start and goal configurations, each
  (len(idx), nq), of the envs ``idx``, env ``idx[k]`` drawing only from ``rngs[idx[k]]``
  (``core.sample_admissible`` draws admissible configurations, ``core.check_start`` refuses
  an unsafe fixed one, ``core.mirror`` reflects them).
- ``success(core, error, speed) -> (N, n_arms) bool``: from each arm's ``||q_i - goal_i||``
  and ``||dq_i||``.
- ``reward(core, action, info, terminated) -> dict``: the four terms ``REWARD_TERMS``, each
  (N, n_arms); the env's reward is their sum. It reads the step's info, so it runs after the
  physics step; the core therefore calls it once more, on an env's first reset (the reset's
  info, which has every step key; hold actions, nothing terminated), and refuses a result
  that lacks a term or has the wrong shape there, before any step. It must not keep state.
- ``description``: the task's paragraph of the env manual's Starting State section.
- optional observation extras: ``observation_extras``, a tuple of blocks ``(name, size, low,
  high)`` appended to every arm's observation (and, per arm, to the global state's end), and
  ``observe_extras(core) -> (N, n_arms, total size)``, their values at the current states
  (after every reset and step; within ``[low, high]``, or the env raises naming the block).
  The built-in tasks have none, so their spaces are the core's.

``Task`` holds the default formulas (the manual's Rewards and Episode End sections); the
built-in tasks ``"paper"``, ``"random"`` and ``"crossing"`` subclass it and differ only in
``reset`` (and ``check``). ``register_task(name, cls)`` adds a task, refusing a class that lacks
a method (or inherits ``Task.reset``, which only raises) or whose methods cannot be called as
the core calls them (``SIGNATURES``); ``TASKS`` is a read-only, live view of the registry
(name -> class), and ``EnvConfig(task=name)`` accepts any name in it.
The registry is per process: register a task before making envs (in every worker process of
an async vector env).
"""

from __future__ import annotations

import inspect

import numpy as np

from ._registry import Registry

__all__ = ["BUILTIN_TASKS", "REQUIRED_ATTRIBUTES", "REQUIRED_METHODS", "REWARD_TERMS", "SIGNATURES", "TASKS",
           "AdversarialTask", "CrossingTask", "PaperTask", "RandomTask", "Task", "extras_problem", "make_task",
           "register_task", "reward_terms_problem", "task_names", "unregister_task"]

REWARD_TERMS = ("reward_error", "reward_effort", "reward_success", "reward_collision")
REQUIRED_METHODS = ("check", "reset", "success", "reward")
REQUIRED_ATTRIBUTES = ("description",)


class Task:
    """The default task formulas; a new task subclasses this and overrides what differs
    (at least ``reset`` and ``description``)."""

    description = ""
    observation_extras: tuple = ()  # (name, size, low, high) blocks appended to every arm's observation

    def observe_extras(self, core) -> np.ndarray:
        """(N, n_arms, sum of the extras' sizes): the ``observation_extras`` blocks of every arm at the
        current states, in their order; called only for a task that declares some."""
        raise NotImplementedError(f"{type(self).__name__} declares observation_extras and must define "
                                  f"observe_extras(core)")

    def __init__(self, scene, config):
        self.scene = scene
        self.config = config

    def check(self, core) -> None:
        """Called once ``core`` (the ``ArmsCore``) is built; nothing to check by default."""

    def reset(self, core, rngs, idx) -> tuple[np.ndarray, np.ndarray]:
        """(q0, goal), each (len(idx), nq): the start and goal of envs ``idx``."""
        raise NotImplementedError(f"{type(self).__name__} must define reset(core, rngs, idx)")

    def success(self, core, error, speed) -> np.ndarray:
        """(N, n_arms): ``error < success_tol`` and ``||dq_i|| < success_vel_tol``."""
        return (error < self.config.success_tol) & (speed < self.config.success_vel_tol)

    def body_reward(self, core, info) -> np.ndarray:
        """(N, n_agent_bodies): the reward of every moving body an agent drives (``apf_envs.moving``,
        ``motion="agent"``) for a step, from its info; 0 by default (the arms' task gives them nothing to do)."""
        return np.zeros((core.num_envs, len(core.body_agents)))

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
            # early would otherwise pay (an unshielded learner would learn to crash); with
            # on_contact="stop" (no contact ends anything) on every step with a contact
            "reward_collision": np.where((terminated | (c.on_contact == "stop")) & collided, -c.collision_penalty,
                                         0.0),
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
        core.check_start(self.q0, self.goal)

    def reset(self, core, rngs, idx):
        shape = (len(idx), self.scene.nq)
        return np.broadcast_to(self.q0, shape), np.broadcast_to(self.goal, shape)


class RandomTask(Task):
    """Start, then goal, drawn uniformly and kept only if admissible (arm by arm in a scene of
    more than two arms: ``apf_envs.sampling``)."""

    description = ("start and goal drawn uniformly from ``[-pi, pi]`` per joint with the env's seed, each "
                   "kept only if every guarded term is at ``D - r >= start_margin`` and no mounted first link "
                   "overlaps its mount; in a scene of more than two arms (``arms8x6``, where almost no uniform "
                   "draw of every joint is admissible) the arms are placed one after another, each drawn "
                   "uniformly and kept only if clear of itself, the obstacles, its mount and the arms placed "
                   "before it (``apf_envs.sampling``).")

    def reset(self, core, rngs, idx):
        q0 = core.sample_admissible(rngs, idx)
        return q0, core.sample_admissible(rngs, idx)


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
        goal = core.sample_admissible(rngs, idx, np.broadcast_to(self.goal, (len(idx), self.scene.nq)))
        return core.sample_admissible(rngs, idx, core.mirror(goal)), goal


class AdversarialTask(CrossingTask):
    """The crossing task with an adversary: every agent body (a person an agent drives, ``apf_envs.moving``)
    is paid ``exp(-max(d, 0) / CLOSE_SCALE)`` per step for getting close to the arms (d [m] its smallest exact
    distance to any link) and ``TOUCH_BONUS`` on a step it touches a link while the arms move: what breaking
    the braking governor's certificate would take (``apf_envs.braking``, "Moving bodies"). Every step pays in
    (0, 1]: the episode ends when the arms reach their goals, so the human gains from keeping them from it
    (a penalty per step, ``-d``, paid it to let the arms finish: trained so for 301k steps, it closed in less
    than a random walker, ``docs/people.md``)."""

    TOUCH_BONUS = 10.0
    CLOSE_SCALE = 0.5  # [m]
    description = ("the crossing task against an adversary: every moving body an agent drives "
                   "(``bodies=[MovingBody(motion='agent')]``) is rewarded ``exp(-max(d, 0) / 0.5)`` per step for its "
                   "smallest exact distance ``d`` [m] to any link, and ``TOUCH_BONUS`` (10) for touching a link while "
                   "the arms move.")

    def check(self, core) -> None:
        if not core.body_agents:
            raise ValueError("task='adversarial' needs a moving body an agent drives: bodies=[MovingBody(..., "
                             "motion='agent')] (apf_envs.moving)")

    def body_reward(self, core, info) -> np.ndarray:
        d = core._body_arm_distance().min(axis=1)[:, list(core.bodies.agents)]  # (N, n_agent_bodies)
        moving = ~core._at_rest()[:, None]
        return np.exp(-np.maximum(d, 0.0) / self.CLOSE_SCALE) + np.where((d <= 0) & moving, self.TOUCH_BONUS, 0.0)


BUILTIN_TASKS = {"paper": PaperTask, "random": RandomTask, "crossing": CrossingTask, "adversarial": AdversarialTask}
# How the core calls each method (after self): the arguments a registered class's methods must take.
SIGNATURES = {"__init__": ("scene", "config"), "check": ("core",), "reset": ("core", "rngs", "idx"),
              "success": ("core", "error", "speed"), "reward": ("core", "action", "info", "terminated"),
              "observe_extras": ("core",), "body_reward": ("core", "info")}


def _missing(cls) -> list[str]:
    missing = [f"method {m}()" for m in REQUIRED_METHODS if not callable(getattr(cls, m, None))]
    if issubclass(cls, Task) and cls.reset is Task.reset:  # Task's own only raises NotImplementedError
        missing.append("method reset() (it inherits Task.reset, which only raises NotImplementedError)")
    missing += [f"attribute {a}" for a in REQUIRED_ATTRIBUTES if not isinstance(getattr(cls, a, None), str)]
    if getattr(cls, "observation_extras", ()) and getattr(cls, "observe_extras", None) in (None, Task.observe_extras):
        missing.append("method observe_extras() (it declares observation_extras)")
    return missing


def extras_problem(extras) -> str | None:
    """What is wrong with an ``observation_extras`` declaration (None: nothing)."""
    if not isinstance(extras, tuple):
        return f"observation_extras must be a tuple of (name, size, low, high) blocks, got {type(extras).__name__}"
    names = set()
    for block in extras:
        if not (isinstance(block, tuple) and len(block) == 4):
            return f"an observation_extras block must be a tuple (name, size, low, high), got {block!r}"
        name, size, low, high = block
        ok_bounds = all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in (low, high))
        if not (isinstance(name, str) and name and name not in names):
            return f"observation_extras block {block!r}: its name must be a new, non-empty str"
        if not (isinstance(size, int) and not isinstance(size, bool) and size > 0):
            return f"observation_extras block {name!r}: its size must be an int > 0, got {size!r}"
        if not (ok_bounds and low < high):
            return (f"observation_extras block {name!r}: low and high must be finite numbers with low < high; "
                    f"got {low!r}, {high!r}")
        names.add(name)
    return None


def _bad_signatures(cls) -> list[str]:
    """The methods of cls that cannot be called as the core calls them (``SIGNATURES``)."""
    bad = []
    for method, args in SIGNATURES.items():
        fn = getattr(cls, method, None)
        if not callable(fn) or (method == "__init__" and fn is object.__init__):
            continue
        try:
            sig = inspect.signature(fn)
        except (TypeError, ValueError):  # a builtin or C method: nothing to check
            continue
        bound = isinstance(inspect.getattr_static(cls, method, None), (staticmethod, classmethod))
        try:
            sig.bind(*args) if bound else sig.bind(None, *args)  # self, then the arguments
        except TypeError:
            bad.append(f"{method}{sig} (called as {method}(self, {', '.join(args)}))")
    return bad


def _check_task(name: str, cls: type) -> None:
    missing = _missing(cls)
    if missing:
        raise ValueError(f"task {name!r} ({cls.__qualname__}) lacks {', '.join(missing)}; a task needs methods "
                         f"{REQUIRED_METHODS} and a str description (subclass apf_envs.tasks.Task)")
    problem = extras_problem(getattr(cls, "observation_extras", ()))
    if problem:
        raise ValueError(f"task {name!r} ({cls.__qualname__}): {problem}")
    bad = _bad_signatures(cls)
    if bad:
        raise ValueError(f"task {name!r} ({cls.__qualname__}) has methods the env cannot call: {'; '.join(bad)}")


def reward_terms_problem(terms, shape) -> str | None:
    """What is wrong with a ``reward()`` result for envs of info shape ``shape`` (N, n_arms):
    None if it is a dict of exactly ``REWARD_TERMS``, each of that shape."""
    if not isinstance(terms, dict):
        return f"got {type(terms).__name__}, not a dict"
    missing = [k for k in REWARD_TERMS if k not in terms]
    extra = [k for k in terms if k not in REWARD_TERMS]
    wrong = {k: np.shape(terms[k]) for k in REWARD_TERMS if k in terms and np.shape(terms[k]) != tuple(shape)}
    if not (missing or extra or wrong):
        return None
    parts = ([f"missing {missing}"] if missing else []) + ([f"unknown {extra}"] if extra else []) + (
        [f"shapes {wrong}"] if wrong else [])
    return "; ".join(parts)


_TASKS = Registry("task", "cls(scene, config)", _check_task)
TASKS = _TASKS.view  # read-only, live: name -> task class


def register_task(name: str, cls: type) -> type:
    """Register task class ``cls`` as ``EnvConfig(task=name)``; returns ``cls``. Refuses
    (``ValueError``) a name already taken or a class lacking part of the interface (methods
    ``REQUIRED_METHODS``, ``reset`` its own rather than ``Task``'s, a str ``description``) or
    with a method that cannot take the core's arguments (``SIGNATURES``), naming the task and
    what is missing. The reward terms are checked at an env's first reset (``reward`` needs an
    info)."""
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
