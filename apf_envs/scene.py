"""Scene model: arms, obstacles (rectangles, circles, capsules: ``apf_envs.shapes``), and the pairs a
shield must guard.

Everything here is a frozen dataclass validated on construction, so a scene that
exists is a scene the simulator can run. Bodies are numbered globally: the links
of every arm in arm order (arm 0 link 0, arm 0 link 1, ...), then the obstacles.
Links and joints are counted from 0 in code; the paper counts from 1.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import shapes

__all__ = ["OBSTACLE_SHAPES", "PAPER_SPHERE_RADII", "Arm", "Obstacle", "Scene", "arms8x6_scene",
           "holding_torque_limits", "paper_scene", "preset_joint_limits"]

# The built-in shapes (``apf_envs.shapes``: more may be registered); the index is the shape code of
# ``Scene.body_shapes`` and of the kernel's ``World.obs[..., O_SHAPE]`` (0 = rectangle, 1 = circle, 2 = capsule:
# ``kernel.RECTANGLE``, ``kernel.CIRCLE``, ``kernel.CAPSULE``).
OBSTACLE_SHAPES = ("rectangle", "circle", "capsule")


def _floats(name: str, values, *, length: int | None = None, positive: bool = False) -> tuple:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of numbers, got {values!r}") from None
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a flat sequence of numbers, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name} must have {length} entries, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be > 0 everywhere, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


def _positive(name: str, value) -> float:
    """A finite number > 0 (not a bool), as a float; else ValueError naming ``name``."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class Arm:
    """A planar revolute arm of uniform rectangular links.

    base: (2,) position of joint 0 [m]; lengths, widths: (n,) [m]; masses: (n,) [kg].
    Link j's centre is at mid-link, its inertia about the centre is m (l^2 + w^2) / 12.
    mount: index into ``Scene.obstacles`` of the obstacle link 0 stands on, or None. The two
    are in contact at the joint by construction, so that one pair is not guarded by the
    shield (joint limits are what keep a first link off its mount); it is audited all the
    same, with the link's joint housing (its first ``w/2`` of length) excluded
    (``Scene.audit_pairs``).
    spheres: (n,) number of covering spheres per link for the traditional sphere shield;
    None picks ``ceil(l / (2 w))`` per link.
    torque_limits: (n,) the largest torque each joint's motor delivers [N m] (> 0), or None
    (unlimited). joint_limits: (n,) pairs (lower, upper) [rad], lower < upper, of each joint's
    travel, or None (a joint turns freely). A scene checks its goals and starts against them
    (``Scene``); ``docs/limits.md`` says how the presets' values were chosen.
    link_shapes: each link's shape (``apf_envs.shapes``), one name for every link or (n,) names;
    None: rectangles. A ``"capsule"`` link is the stadium inscribed in its length x width
    rectangle (the points within w/2 of the segment between the two half-width points on its
    axis): a subset of the rectangle, so its envelopes are tighter; its mass and inertia stay the
    rectangle's (``inertias``), and its covering spheres too (the sphere shield).
    """

    base: tuple[float, float]
    lengths: tuple[float, ...]
    widths: tuple[float, ...]
    masses: tuple[float, ...]
    mount: int | None = None
    spheres: tuple[int, ...] | None = None
    torque_limits: tuple[float, ...] | None = None
    joint_limits: tuple[tuple[float, float], ...] | None = None
    link_shapes: tuple[str, ...] | str | None = None

    def __post_init__(self):
        lengths = _floats("Arm.lengths", self.lengths, positive=True)
        n = len(lengths)
        if n == 0:
            raise ValueError("Arm.lengths must have at least one link, got 0")
        object.__setattr__(self, "lengths", lengths)
        object.__setattr__(self, "base", _floats("Arm.base", self.base, length=2))
        object.__setattr__(self, "widths", _floats("Arm.widths", self.widths, length=n, positive=True))
        object.__setattr__(self, "masses", _floats("Arm.masses", self.masses, length=n, positive=True))
        if self.mount is not None and (not isinstance(self.mount, int) or self.mount < 0):
            raise ValueError(f"Arm.mount must be None or an obstacle index >= 0, got {self.mount!r}")
        if self.spheres is None:
            counts = tuple(max(1, math.ceil(l / (2 * w))) for l, w in zip(lengths, self.widths))
        else:
            counts = tuple(self.spheres)
            if len(counts) != n or not all(isinstance(c, (int, np.integer)) and c >= 1 for c in counts):
                raise ValueError(
                    f"Arm.spheres must be {n} integers >= 1 (one per link), got {self.spheres!r}"
                )
            counts = tuple(int(c) for c in counts)
        object.__setattr__(self, "spheres", counts)
        if self.torque_limits is not None:
            object.__setattr__(self, "torque_limits",
                               _floats("Arm.torque_limits", self.torque_limits, length=n, positive=True))
        if self.joint_limits is not None:
            try:
                lim = np.asarray(self.joint_limits, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"Arm.joint_limits must be {n} pairs (lower, upper) [rad], got "
                                 f"{self.joint_limits!r}") from None
            if lim.shape != (n, 2):
                raise ValueError(f"Arm.joint_limits must be {n} pairs (lower, upper) [rad] (one per joint), got "
                                 f"shape {lim.shape}")
            for j, (lo, hi) in enumerate(lim):
                if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                    raise ValueError(f"Arm.joint_limits[{j}] must be finite with lower < upper [rad], got "
                                     f"({lo!r}, {hi!r})")
            object.__setattr__(self, "joint_limits", tuple((float(lo), float(hi)) for lo, hi in lim))
        link_shapes = self.link_shapes
        if link_shapes is None:
            link_shapes = ("rectangle",) * n
        elif isinstance(link_shapes, str):
            link_shapes = (link_shapes,) * n
        link_shapes = tuple(link_shapes)
        if len(link_shapes) != n or not all(isinstance(k, str) and k in shapes.names() for k in link_shapes):
            raise ValueError(f"Arm.link_shapes must be None, one shape name or {n} names (one per link) from "
                             f"{shapes.names()}, got {self.link_shapes!r}")
        for j, (k, l, w) in enumerate(zip(link_shapes, lengths, self.widths)):
            shapes.get(k).check(f"Arm.link_shapes[{j}]", l, w, 0.0)
            shapes.radius_of(k, l, w)
        object.__setattr__(self, "link_shapes", link_shapes)

    @property
    def dof(self) -> int:
        return len(self.lengths)

    def max_gravity_torque(self, g0: float = 9.81) -> np.ndarray:
        """(n,) the largest static gravity torque ``|g_j(q)|`` over every configuration [N m]: the
        arm stretched horizontally, g0 sum_{k >= j} m_k (distance from joint j to link k's centre)."""
        reach = np.cumsum((0.0,) + self.lengths)  # joint j sits at reach[j] along a straight arm
        centres = reach[:-1] + 0.5 * np.asarray(self.lengths)
        m = np.asarray(self.masses)
        return np.array([abs(g0) * np.sum(m[j:] * (centres[j:] - reach[j])) for j in range(self.dof)])

    @property
    def inertias(self) -> tuple[float, ...]:
        """Rotational inertia of each link about its centre [kg m^2]."""
        return tuple(m * (l * l + w * w) / 12.0 for m, l, w in zip(self.masses, self.lengths, self.widths))


@dataclass(frozen=True)
class Obstacle:
    """A static body: centre (2,) [m], angle [rad] of its length axis, length and width [m].

    shape: a name in the shape table (``apf_envs.shapes``): ``"rectangle"`` (the default: a length x
    width rectangle), ``"circle"`` (a disc of diameter ``length == width``, radius ``radius``; its
    angle is 0: a disc has no orientation, ``Obstacle.circle`` makes one) or ``"capsule"`` (the points
    within ``width / 2`` of a segment of length ``length - width`` along its angle,
    ``Obstacle.capsule`` makes one). ``Scene.body_sizes`` gives a circle as (2 R, 2 R), its
    bounding square; the shields and the audit treat it as the disc.
    name: how ``Scene.body_names`` calls it (default ``obstacle_<index>``).
    speed_bound: the fastest it may translate [m/s] (0, the default: it is static). A body with a
    bound > 0 is a moving body (``apf_envs.moving``: a person in the cell, 1.6 m/s the walking
    speed ISO/TS 15066 assumes): its pose here is where it starts, the envs move it every control
    period, and the braking governor charges every pair with it the body's travel at this bound.
    """

    center: tuple[float, float]
    angle: float
    length: float
    width: float
    name: str | None = None
    shape: str = "rectangle"
    speed_bound: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "center", _floats("Obstacle.center", self.center, length=2))
        angle = _floats("Obstacle.angle", [self.angle])[0]
        object.__setattr__(self, "angle", angle)
        object.__setattr__(self, "length", _positive("Obstacle.length", self.length))
        object.__setattr__(self, "width", _positive("Obstacle.width", self.width))
        if self.name is not None and not (isinstance(self.name, str) and self.name):
            raise ValueError(f"Obstacle.name must be None or a non-empty string, got {self.name!r}")
        if not (isinstance(self.shape, str) and self.shape in shapes.names()):
            raise ValueError(f"Obstacle.shape must be one of {shapes.names()} (apf_envs.shapes), got {self.shape!r}")
        shapes.get(self.shape).check(f"Obstacle {self.name or ''}".rstrip(), self.length, self.width, self.angle)
        shapes.radius_of(self.shape, self.length, self.width)
        v = self.speed_bound
        if not (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
                and v >= 0):
            raise ValueError(f"Obstacle {self.name or ''}".rstrip() + f": speed_bound must be a finite number >= 0 "
                             f"[m/s] (0: static), got {v!r}")
        object.__setattr__(self, "speed_bound", float(v))

    @classmethod
    def circle(cls, center, radius, name: str | None = None, speed_bound: float = 0.0) -> Obstacle:
        """A disc of ``radius`` [m] centred at ``center`` (2,) [m]: length = width = 2 radius, angle 0;
        ``speed_bound`` > 0 makes it a moving body (a person seen from above: radius about 0.25 m)."""
        radius = _positive("Obstacle.circle radius", radius)
        return cls(center=center, angle=0.0, length=2.0 * radius, width=2.0 * radius, name=name, shape="circle",
                   speed_bound=speed_bound)

    @property
    def moving(self) -> bool:
        """Whether it may move (``speed_bound`` > 0)."""
        return self.speed_bound > 0.0

    @classmethod
    def capsule(cls, start, end, radius, name: str | None = None) -> Obstacle:
        """A capsule (stadium): the points within ``radius`` [m] of the segment from ``start`` to ``end``
        (each (2,) [m]): length = ``|end - start|`` + 2 radius, width = 2 radius, along the segment."""
        radius = _positive("Obstacle.capsule radius", radius)
        start = np.asarray(_floats("Obstacle.capsule start", start, length=2))
        end = np.asarray(_floats("Obstacle.capsule end", end, length=2))
        seg = float(np.hypot(*(end - start)))
        if not seg > 0.0:
            raise ValueError(f"Obstacle.capsule: start and end must differ (a degenerate segment is a circle: "
                             f"Obstacle.circle), got start = end = {tuple(start)}")
        d = end - start
        return cls(center=tuple(0.5 * (start + end)), angle=math.atan2(d[1], d[0]), length=seg + 2.0 * radius,
                   width=2.0 * radius, name=name, shape="capsule")

    @property
    def rounding(self) -> float:
        """Its rounding radius [m] (``apf_envs.shapes``): 0 for a rectangle, a circle's radius, half a
        capsule's width."""
        return shapes.radius_of(self.shape, self.length, self.width)

    @property
    def radius(self) -> float:
        """The radius of the smallest disc about its centre that holds it [m]: a circle's radius, a
        rectangle's half diagonal, half a capsule's length."""
        R = self.rounding
        return 0.5 * math.hypot(self.length - 2.0 * R, self.width - 2.0 * R) + R

    @property
    def is_circle(self) -> bool:
        return self.shape == "circle"


@dataclass(frozen=True)
class Scene:
    """Arms and obstacles, the shield parameters, and (optionally) a task.

    rho: avoidance range of eq. (7) [m]; eps, delta: envelope parameters of eqs. (8)-(10).
    gravity: g0 [m/s^2] along -y. goals, initial: per-arm joint configurations [rad];
    stiffness, damping: per-arm diagonals of A and B in eq. (6a).
    rho_joint: the avoidance range of a joint limit [rad] (the joint-space eq. (7) term a shield
    adds for every limited joint, ``docs/limits.md``).

    An arm's limits (``Arm.torque_limits``, ``Arm.joint_limits``) are checked against the
    scene: every goal and start must lie strictly inside the joint limits, and every joint's
    torque limit must exceed the gravity torque that holds its goal.
    """

    arms: tuple[Arm, ...]
    obstacles: tuple[Obstacle, ...] = ()
    rho: float = 0.25
    eps: float = 0.02
    delta: float = 8.0
    gravity: float = 9.81
    goals: tuple[tuple[float, ...], ...] | None = None
    initial: tuple[tuple[float, ...], ...] | None = None
    stiffness: tuple[tuple[float, ...], ...] | None = None
    damping: tuple[tuple[float, ...], ...] | None = None
    name: str = "custom"
    rho_joint: float = 0.2
    # Bodies drawn but never collided with: (center, angle, l, w). The presets have none: what
    # an arm can touch is an obstacle, so the shield guards it and the audit checks it.
    decorations: tuple[Obstacle, ...] = field(default=())

    def __post_init__(self):
        arms = tuple(self.arms)
        if not arms or not all(isinstance(a, Arm) for a in arms):
            raise ValueError("Scene.arms must be a non-empty sequence of Arm")
        obstacles = tuple(self.obstacles)
        if not all(isinstance(o, Obstacle) for o in obstacles):
            raise ValueError("Scene.obstacles must be a sequence of Obstacle")
        for i, arm in enumerate(arms):
            if arm.mount is not None and arm.mount >= len(obstacles):
                raise ValueError(
                    f"arms[{i}].mount = {arm.mount} but the scene has {len(obstacles)} obstacles"
                )
            if arm.mount is not None and obstacles[arm.mount].moving:
                raise ValueError(f"arms[{i}].mount = {arm.mount} is a moving body (speed_bound "
                                 f"{obstacles[arm.mount].speed_bound:g} m/s): an arm's mount is static")
        object.__setattr__(self, "arms", arms)
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "decorations", tuple(self.decorations))
        for key in ("rho", "eps", "delta", "rho_joint"):
            object.__setattr__(self, key, _positive(f"Scene.{key}", getattr(self, key)))
        object.__setattr__(self, "gravity", _floats("Scene.gravity", [self.gravity])[0])
        for key, positive in (("goals", False), ("initial", False), ("stiffness", True), ("damping", True)):
            value = getattr(self, key)
            if value is None:
                continue
            if len(value) != len(arms):
                raise ValueError(f"Scene.{key} must have one entry per arm ({len(arms)}), got {len(value)}")
            object.__setattr__(
                self,
                key,
                tuple(
                    _floats(f"Scene.{key}[{i}]", v, length=arm.dof, positive=positive)
                    for i, (v, arm) in enumerate(zip(value, arms))
                ),
            )
        self._check_limits()

    def _check_limits(self) -> None:
        """Goals and starts inside the joint limits; goals held against gravity within the torque limits."""
        from .dynamics import gravity  # dynamics imports this module

        for key in ("initial", "goals"):
            for i, (arm, q) in enumerate(zip(self.arms, getattr(self, key) or ())):
                for j, (lo, hi) in enumerate(arm.joint_limits or ()):
                    if not lo < q[j] < hi:
                        raise ValueError(f"Scene.{key}[{i}] (arm {i}) joint {j} is {q[j]:.6g} rad, outside its joint "
                                         f"limits ({lo:.6g}, {hi:.6g}) rad (Arm.joint_limits)")
        for i, (arm, q) in enumerate(zip(self.arms, self.goals or ())):
            if arm.torque_limits is None:
                continue
            need = np.abs(gravity(arm, np.asarray(q), self.gravity))
            for j, (t, lim) in enumerate(zip(need, arm.torque_limits)):
                if t >= lim:
                    raise ValueError(f"arm {i} joint {j}: torque limit {lim:.6g} N m cannot hold the goal against "
                                     f"gravity ({t:.6g} N m needed; Arm.torque_limits)")

    @property
    def has_limits(self) -> bool:
        """Whether any arm has torque or joint limits."""
        return any(a.torque_limits is not None or a.joint_limits is not None for a in self.arms)

    def torque_limit_vector(self) -> np.ndarray:
        """(nq,) every joint's torque limit [N m], all arms concatenated; inf where unlimited."""
        return np.concatenate([np.asarray(a.torque_limits if a.torque_limits is not None else [math.inf] * a.dof)
                               for a in self.arms])

    def joint_limit_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each (nq,) [rad], all arms concatenated; -inf and inf where a joint is free."""
        lim = np.concatenate([np.asarray(a.joint_limits if a.joint_limits is not None else [(-math.inf, math.inf)]
                                         * a.dof).reshape(-1, 2) for a in self.arms])
        return lim[:, 0].copy(), lim[:, 1].copy()

    # -- sizes and indexing -------------------------------------------------
    @cached_property  # a frozen scene: computed once (the envs read these every step)
    def dofs(self) -> tuple[int, ...]:
        return tuple(a.dof for a in self.arms)

    @cached_property  # a frozen scene: computed once (the envs read these every step)
    def nq(self) -> int:
        return sum(self.dofs)

    @cached_property  # a frozen scene: computed once (the envs read these every step)
    def arm_slices(self) -> tuple[slice, ...]:
        """Slices of the flat joint vector (all arms concatenated) belonging to each arm."""
        starts = np.cumsum((0,) + self.dofs)
        return tuple(slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:]))

    @property
    def n_links(self) -> int:
        return self.nq

    @property
    def moving(self) -> tuple[int, ...]:
        """The indices of the moving obstacles (``Obstacle.speed_bound`` > 0), in obstacle order."""
        return tuple(k for k, o in enumerate(self.obstacles) if o.moving)

    @property
    def n_bodies(self) -> int:
        return self.n_links + len(self.obstacles)

    def body_names(self) -> tuple[str, ...]:
        names = [f"arm_{i}.link_{j}" for i, arm in enumerate(self.arms) for j in range(arm.dof)]
        names += [o.name or f"obstacle_{k}" for k, o in enumerate(self.obstacles)]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique, got {names}")
        return tuple(names)

    def body_sizes(self) -> np.ndarray:
        """(n_bodies, 2) (length, width) of every body [m]."""
        sizes = [(l, w) for arm in self.arms for l, w in zip(arm.lengths, arm.widths)]
        sizes += [(o.length, o.width) for o in self.obstacles]
        return np.asarray(sizes, dtype=float).reshape(-1, 2)

    def body_shapes(self) -> np.ndarray:
        """(n_bodies,) int shape code of every body (index into ``apf_envs.shapes.names()``, whose first
        entries are ``OBSTACLE_SHAPES``): 0 a rectangle, 1 a circle, 2 a capsule."""
        table = shapes.names()
        codes = [table.index(s) for arm in self.arms for s in arm.link_shapes]
        codes += [table.index(o.shape) for o in self.obstacles]
        return np.asarray(codes, dtype=np.int64)

    def body_radii(self) -> np.ndarray:
        """(n_bodies,) every body's rounding radius [m] (``apf_envs.shapes``): a body is its core rectangle,
        its size less twice this, swept by a disc of this radius."""
        radii = [shapes.radius_of(s, l, w) for arm in self.arms for s, l, w in zip(arm.link_shapes, arm.lengths,
                                                                                      arm.widths)]
        radii += [o.rounding for o in self.obstacles]
        return np.asarray(radii, dtype=float)

    def link_owner(self) -> np.ndarray:
        """(n_links,) arm index of every link."""
        return np.repeat(np.arange(len(self.arms)), self.dofs)

    def pairs(self) -> np.ndarray:
        """(P, 2) global body indices of every guarded pair, a < b.

        Pair rules (eq. (5) plus obstacles): all link pairs between different arms;
        non-adjacent links of one arm (``|j - l| >= 2``); every link with every obstacle
        except an arm's first link with the obstacle it is mounted on.
        """
        out = []
        offsets = np.cumsum((0,) + self.dofs)
        for i, arm_i in enumerate(self.arms):
            for j in range(arm_i.dof):
                a = offsets[i] + j
                for l in range(j + 2, arm_i.dof):
                    out.append((a, offsets[i] + l))
                for k in range(i + 1, len(self.arms)):
                    for l in range(self.arms[k].dof):
                        out.append((a, offsets[k] + l))
                for o in range(len(self.obstacles)):
                    if j == 0 and arm_i.mount == o:
                        continue
                    out.append((a, self.n_links + o))
        return np.asarray(out, dtype=np.intp).reshape(-1, 2)

    def mount_pairs(self) -> np.ndarray:
        """(k, 2) global body indices (first link, mount) of every mounted arm: the pairs in
        contact at the joint by construction, left out of ``pairs()``."""
        firsts = np.cumsum((0,) + self.dofs)[:-1]
        out = [(int(firsts[i]), self.n_links + arm.mount) for i, arm in enumerate(self.arms) if arm.mount is not None]
        return np.asarray(out, dtype=np.intp).reshape(-1, 2)

    def audit_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Every pair of bodies that can physically meet, for the exact audit: ``pairs()``, then
        ``mount_pairs()``. Returns (pairs (P_audit, 2), trim (P_audit,) [m]): the length cut
        from body a of each pair at its joint end before the exact distance is taken. It is 0
        but for a mount pair, where it is the link's half width: the joint housing, which
        touches the mount by construction, is excluded geometrically (not the whole pair), so
        a first link swung into what it stands on is an overlap like any other."""
        mounts = self.mount_pairs()
        widths = self.body_sizes()[:, 1]
        trim = np.concatenate([np.zeros(len(self.pairs())), 0.5 * widths[mounts[:, 0]]])
        return np.concatenate([self.pairs(), mounts]).astype(np.intp).reshape(-1, 2), trim

    def pair_name(self, pair: int | Sequence[int]) -> str:
        a, b = self.pairs()[pair] if np.ndim(pair) == 0 else pair
        names = self.body_names()
        return f"{names[a]} / {names[b]}"

    # -- flat vectors -------------------------------------------------------
    def flat(self, per_arm, name: str = "q") -> np.ndarray:
        """Concatenate per-arm vectors into the flat (nq,) vector, checking lengths."""
        if len(per_arm) != len(self.arms):
            raise ValueError(f"{name} must have one entry per arm ({len(self.arms)}), got {len(per_arm)}")
        parts = [
            np.asarray(_floats(f"{name}[{i}]", v, length=arm.dof))
            for i, (v, arm) in enumerate(zip(per_arm, self.arms))
        ]
        return np.concatenate(parts)

    def split(self, flat) -> list[np.ndarray]:
        """Split a (..., nq) array into per-arm (..., n_i) views."""
        flat = np.asarray(flat)
        if flat.shape[-1] != self.nq:
            raise ValueError(f"expected a last axis of length nq = {self.nq}, got shape {flat.shape}")
        return [flat[..., s] for s in self.arm_slices]

    def gain_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat diagonals of A and B; a scene without gains is refused here."""
        if self.stiffness is None or self.damping is None:
            raise ValueError("this scene has no stiffness/damping gains; pass Scene(stiffness=..., damping=...)")
        return self.flat(self.stiffness, "stiffness"), self.flat(self.damping, "damping")


# Table I, "radius (m)" row: the paper's sphere radii, kept to report against the
# covering radii we use (DESIGN.md 2b: 0.112 and 0.097 fall short of covering).
PAPER_SPHERE_RADII = ((0.146, 0.112, 0.135, 0.097), (0.146, 0.146, 0.097, 0.097))


def holding_torque_limits(arm: Arm, g0: float = 9.81, factor: float = 2.0, step: float = 10.0) -> tuple[float, ...]:
    """Torque limits sized as for a motor: ``factor`` times each joint's worst static gravity
    torque (``Arm.max_gravity_torque``: the arm stretched horizontally), rounded up to a whole
    multiple of ``step`` [N m]. The presets' choice (``docs/limits.md``): twice the worst case
    leaves as much again for acceleration, braking and the shield wherever the arm is."""
    need = factor * arm.max_gravity_torque(g0)
    return tuple(float(step * math.ceil(t / step)) for t in need)


def preset_joint_limits(dof: int) -> tuple[tuple[float, float], ...]:
    """The presets' joint travel [rad]: the first joint within 39.6 degrees of the vertical,
    (0.28 pi, 0.72 pi), so a first link stays clear of what it stands on (below 45 degrees its
    lower edge meets the mount just past the joint housing); every other joint +-170 degrees,
    a usual hard-stop range for a revolute joint (links cannot fold onto each other)."""
    return ((0.28 * math.pi, 0.72 * math.pi),) + ((-17 * math.pi / 18, 17 * math.pi / 18),) * (dof - 1)


def _with_limits(arm: Arm, g0: float, torque: bool, joints: bool) -> Arm:
    """The presets' arm with torque limits (``torque``) and joint limits (``joints``)."""
    return dataclasses.replace(arm, torque_limits=holding_torque_limits(arm, g0) if torque else None,
                               joint_limits=preset_joint_limits(arm.dof) if joints else None)


def paper_scene(base_separation: float = 3.0, limits: bool = False, joint_limits: bool = True) -> Scene:
    """The paper's Section IV-B scene (Table I), completed with our choices.

    The paper gives neither base positions nor initial configurations; these are
    ours (DESIGN.md 2b): bases at (-1.5, 0.5) and (+1.5, 0.5) on 0.5 m pedestals
    above the wall; each arm starts as the mirror image of its goal,
    q1(0) = [pi/2, pi/2, pi/2, -pi/2] and q2(0) = [pi/2, -pi/2, -pi/6, -pi/2].
    Obstacles: the wall (``obstacle_0``: 6 m x 0.05 m, centred at the origin, angle 0),
    paired with every link (a 1.0 m first link on a 0.5 m pedestal reaches it), and the two
    pedestals (``pedestal_0``, ``pedestal_1``: 0.2 m wide, from the wall's top to the base),
    paired with every link but the first link standing on each (its mount: in contact at
    the joint by construction, audited with the joint housing excluded).
    Paper values: A = diag(9, 6, 4, 4), B = diag(8, 8, 8, 8), rho = 0.25 m,
    eps = 0.02, delta = 8, q1d = [pi/2, -pi/2, -pi/2, pi/2], q2d = [pi/2, pi/2, pi/6, pi/2].

    base_separation: distance between the bases [m] (3.0 is the preset; 2.5 gives the
    APF deadlock of DESIGN.md 2b). limits: give the arms torque limits
    (``holding_torque_limits``: 180, 80, 50, 10 N m for arm 0 and 180, 80, 20, 10 N m for
    arm 1); False (the default) is the paper's unlimited torque. joint_limits: the joints'
    travel of ``preset_joint_limits`` (True, the default: a real arm's hard stops, the first
    joint's keeping each first link off its pedestal, so that pair is guarded like every other,
    ``certificate.mount_guard``); False is the paper's free joints, where nothing keeps a first
    link off its pedestal (issue 23).
    """
    half = _positive("base_separation", base_separation) / 2
    pi = math.pi
    arm1 = Arm(base=(-half, 0.5), lengths=(1.0, 0.5, 1.0, 0.5), widths=(0.15, 0.15, 0.1, 0.1),
               masses=(2.0, 1.0, 2.0, 1.0), mount=1, spheres=(4, 3, 4, 3))
    arm2 = Arm(base=(half, 0.5), lengths=(1.0, 1.0, 0.5, 0.5), widths=(0.15, 0.15, 0.1, 0.1),
               masses=(2.0, 2.0, 1.0, 1.0), mount=2, spheres=(4, 4, 3, 3))
    wall = Obstacle(center=(0.0, 0.0), angle=0.0, length=6.0, width=0.05)
    if limits or joint_limits:
        arm1, arm2 = (_with_limits(a, 9.81, limits, joint_limits) for a in (arm1, arm2))
    pedestal_h = 0.5 - 0.025
    pedestals = tuple(
        Obstacle(center=(x, 0.025 + pedestal_h / 2), angle=pi / 2, length=pedestal_h, width=0.2, name=f"pedestal_{k}")
        for k, x in enumerate((-half, half))
    )
    return Scene(
        arms=(arm1, arm2),
        obstacles=(wall,) + pedestals,
        rho=0.25,
        eps=0.02,
        delta=8.0,
        gravity=9.81,
        goals=((pi / 2, -pi / 2, -pi / 2, pi / 2), (pi / 2, pi / 2, pi / 6, pi / 2)),
        initial=((pi / 2, pi / 2, pi / 2, -pi / 2), (pi / 2, -pi / 2, -pi / 6, -pi / 2)),
        stiffness=((9, 6, 4, 4), (9, 6, 4, 4)),
        damping=((8, 8, 8, 8), (8, 8, 8, 8)),
        name="paper",
    )


def arms8x6_scene(limits: bool = False, joint_limits: bool = True) -> Scene:
    """Eight 6-link arms in a row on one floor, every arm within reach of its neighbours: the
    benchmark scene for scaling (8 x 6 = 48 links, 1,224 guarded pairs). Every base stands on
    the floor (its mount): a first link and the floor are in contact by construction, so that
    pair is audited (joint housing excluded), and the first joint's limits keep the link off the
    floor (``joint_limits``, the default).

    Our design, not the paper's: bases 1 m apart on the floor (a 9 m x 0.05 m wall at y = 0,
    the arms' mount), side walls at x = +-5.6 m; links 0.4, 0.35, 0.3, 0.3, 0.25, 0.2 m long
    (reach 1.8 m), 0.08 to 0.05 m wide, 0.8 to 0.3 kg. Every arm starts straight up; every
    goal leans the arm to the left, over its neighbour's starting position, so each arm must
    pass its neighbour's links on the way.
    Gains A = diag(8, 6, 5, 4, 3, 2), B = diag(6, 5, 4, 3, 2, 1.5); rho, eps, delta as the
    paper's. limits, joint_limits: torque and joint limits as ``paper_scene``'s
    (``holding_torque_limits``, ``preset_joint_limits``).
    """
    pi = math.pi
    lengths = (0.4, 0.35, 0.3, 0.3, 0.25, 0.2)
    widths = (0.08, 0.07, 0.06, 0.06, 0.05, 0.05)
    masses = (0.8, 0.7, 0.6, 0.5, 0.4, 0.3)
    xs = [-3.5 + i for i in range(8)]
    arms = tuple(Arm(base=(x, 0.025), lengths=lengths, widths=widths, masses=masses, mount=0) for x in xs)
    if limits or joint_limits:
        arms = tuple(_with_limits(a, 9.81, limits, joint_limits) for a in arms)
    floor = Obstacle(center=(0.0, 0.0), angle=0.0, length=9.0, width=0.05)
    walls = tuple(Obstacle(center=(x, 1.2), angle=pi / 2, length=2.4, width=0.05) for x in (-5.6, 5.6))
    lean = (0.6, 0.3, 0.2, 0.1, -0.2, -0.3)
    goals = tuple(tuple((pi / 2 if j == 0 else 0.0) + v for j, v in enumerate(lean)) for _ in range(8))
    initial = tuple((pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(8))
    return Scene(arms=arms, obstacles=(floor,) + walls, goals=goals, initial=initial,
                 stiffness=((8, 6, 5, 4, 3, 2),) * 8, damping=((6, 5, 4, 3, 2, 1.5),) * 8, name="arms8x6")
