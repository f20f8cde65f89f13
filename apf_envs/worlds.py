"""Per-episode worlds: seeded randomization of base positions, obstacle poses and sizes, and
link masses (domain randomization).

A ``WorldRanges`` holds uniform ranges; ``draw(scene, rng)`` returns a new ``Scene`` of the same
topology (arms, joint counts, link lengths and widths, mounts, obstacle count) with the drawn
world, which the simulator takes per env (``VecSimulator.set_world``). Every range's default is
the identity, and the envs draw nothing at all unless ``randomize`` is given, so an env without
it runs exactly as before (the same generator draws in the same order).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import shapes
from .scene import Scene

__all__ = ["WorldRanges", "world_ranges"]


def check_range(owner: str, name: str, value, low: float = -math.inf, high: float = math.inf,
                scale: bool = False) -> tuple[float, float]:
    """An env option's (low, high) range as floats, or a ValueError naming ``owner.name`` and what is
    accepted: finite, not inverted, inside [low, high], and > 0 for a ``scale`` factor."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a (low, high) pair of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    if lo > hi:
        raise ValueError(f"{owner}.{name} is inverted: low {lo:g} > high {hi:g}")
    if scale and lo <= 0:
        raise ValueError(f"{owner}.{name} is a scale factor: it must be > 0, got {value!r}")
    if lo < low or hi > high:
        raise ValueError(f"{owner}.{name} must lie in [{low:g}, {high:g}], got {value!r}")
    return lo, hi


_PATTERNS = {"low": "at its low end", "high": "at its high end", "alternating": "alternating low, high, ...",
             "alternating_high": "alternating high, low, ..."}


class _Corner:
    """A stand-in for a Generator whose ``uniform(low, high, size)`` returns range ends: every
    value low, every value high, or alternating (counted over all the values it returns)."""

    def __init__(self, pattern: str):
        self.pattern, self.count = pattern, 0

    def uniform(self, low, high, size=None):
        n = 1 if size is None else int(np.prod(size))
        k = self.count + np.arange(n)
        self.count += n
        at_high = {"low": np.zeros(n, bool), "high": np.ones(n, bool), "alternating": k % 2 == 1,
                   "alternating_high": k % 2 == 0}[self.pattern]
        v = np.where(at_high, float(high), float(low))
        return float(v[0]) if size is None else v.reshape(size)


@dataclass(frozen=True)
class WorldRanges:
    """Uniform ranges a reset draws each env's world from (each draw from that env's generator).

    base_x: (low, high) [m] added to each arm's base x (one draw per arm; bases stay at their
    height, on their mounts); a mount that carries one arm only (the paper preset's
    pedestals) moves with its arm, a shared one (the ``arms8x6`` floor) stays.
    obstacle_xy: (low, high) [m] added to x and to y of every obstacle that is no mount (two
    draws each). obstacle_angle: (low, high) [rad] added to its angle. obstacle_scale: (low,
    high) factor on its length and width (one draw each, > 0). A circle is drawn the same way
    but keeps angle 0 and takes the first scale draw as the factor on its radius.
    mass_scale: (low, high) factor on every link's mass (one draw per link, > 0); the inertia
    follows (``Arm.inertias``).
    The defaults are the identity: (0, 0) for offsets, (1, 1) for scales.
    """

    base_x: tuple[float, float] = (0.0, 0.0)
    obstacle_xy: tuple[float, float] = (0.0, 0.0)
    obstacle_angle: tuple[float, float] = (0.0, 0.0)
    obstacle_scale: tuple[float, float] = (1.0, 1.0)
    mass_scale: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = check_range("randomize", f.name, getattr(self, f.name), scale=f.name.endswith("scale"))
            object.__setattr__(self, f.name, value)

    def centre_shift(self) -> float:
        """An upper bound on how far any body centre moves relative to any base [m] (the
        observation bounds grow by it)."""
        bx = max(abs(v) for v in self.base_x)
        ox = max(abs(v) for v in self.obstacle_xy)
        return 2.0 * bx + math.hypot(ox, ox)

    def corners(self, scene: Scene) -> list[tuple[str, str | None, object]]:
        """The extreme worlds of these ranges for ``scene``, which the envs try at construction
        (``ArmsCore._check_worlds``): (label, key, make) with ``make()`` building the world (a
        ``Scene``; it may raise ``ValueError``). First the nominal world (key None); then, for
        each range that is not the identity, the worlds with that range alone drawn (key: its
        name); then, with more than one such range, all of them drawn (key ``"*"``). Each with
        every draw at its range's low end, at its high end, or alternating (low, high, ... and
        high, low, ...: two neighbouring arms' bases, an obstacle's x and y); a range of one
        value gives one world. The corners bound the drawn worlds' geometry for the monotone
        ranges (offsets, scales, masses), not for every angle in between: ``ArmsCore.reset``
        draws a world again where it finds no admissible start."""
        out = [("the nominal world", None, lambda: scene)]
        identity = {f.name: f.default for f in dataclasses.fields(self)}
        varied = [name for name in identity if getattr(self, name) != identity[name]]
        groups = [(name, WorldRanges(**{**identity, name: getattr(self, name)})) for name in varied]
        if len(varied) > 1:
            groups.append(("*", self))
        for key, ranges in groups:
            single = all(getattr(ranges, name)[0] == getattr(ranges, name)[1] for name in identity)
            for pattern in ("low",) if single else _PATTERNS:  # a range of one value: one world
                out.append((f"every draw {'at its one value' if single else _PATTERNS[pattern]}", key,
                            lambda r=ranges, p=pattern: r.draw(scene, _Corner(p))))
        return out

    def draw(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """A new world for ``scene``: the same topology, drawn bases, obstacles and masses."""
        mounts = [arm.mount for arm in scene.arms if arm.mount is not None]
        # a mount under one arm only moves with it
        carried = {arm.mount: i for i, arm in enumerate(scene.arms) if arm.mount is not None
                   and mounts.count(arm.mount) == 1}
        dx = rng.uniform(*self.base_x, size=len(scene.arms))
        arms = tuple(dataclasses.replace(arm, base=(arm.base[0] + dx[i], arm.base[1]),
                                         masses=tuple(np.asarray(arm.masses) * rng.uniform(*self.mass_scale,
                                                                                           size=arm.dof)))
                     for i, arm in enumerate(scene.arms))
        obstacles = []
        for k, o in enumerate(scene.obstacles):
            if k in carried:
                obstacles.append(dataclasses.replace(o, center=(o.center[0] + dx[carried[k]], o.center[1])))
            elif k in mounts:
                obstacles.append(o)
            else:
                oxy = rng.uniform(*self.obstacle_xy, size=2)
                angle = o.angle + rng.uniform(*self.obstacle_angle)
                scale = rng.uniform(*self.obstacle_scale, size=2)
                shape = shapes.get(o.shape)  # the same draws; a disc keeps angle 0 and scales by scale[0]
                length, width = shape.resize(o.length, o.width, scale[0], scale[1])
                obstacles.append(dataclasses.replace(o, center=(o.center[0] + oxy[0], o.center[1] + oxy[1]),
                                                     angle=angle if shape.oriented else o.angle, length=length,
                                                     width=width))
        return dataclasses.replace(scene, arms=arms, obstacles=tuple(obstacles))


def dataclass_of(cls, name: str, value, what: str = "field"):
    """An env option given as None (off), a ``cls`` or a dict of its ``what``s (an unknown key is an
    error listing the accepted ones)."""
    if value is None or isinstance(value, cls):
        return value
    if isinstance(value, dict):
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ValueError(f"{name} has unknown {what}(s) {unknown}; accepted: {names}")
        return cls(**value)
    raise ValueError(f"{name} must be None, a {cls.__name__} or a dict of its {what}s, got {value!r}")


def world_ranges(value) -> WorldRanges | None:
    """``randomize`` as the envs accept it: None (off), a ``WorldRanges``, or a dict of its
    fields (an unknown key is an error listing the accepted ones)."""
    return dataclass_of(WorldRanges, "randomize", value, "range")
