"""Body shapes, registered by name: each is a rectangle swept by a disc.

A body of extents ``(length, width)`` and rounding radius ``R`` is the set of points within ``R``
of its *core*, the ``(length - 2R) x (width - 2R)`` rectangle of the same centre and angle
(the rectangle-swept-sphere of PQP's bounding volumes):

- ``"rectangle"``: ``R = 0``, the core is the body;
- ``"capsule"`` (a stadium: a segment with a radius, the shape of a gripper or a forearm):
  ``R = width / 2``, the core is a segment of length ``length - width``;
- ``"circle"``: ``R = length / 2 = width / 2``, the core is a point.

Everything the shields and the audit need of a pair of such bodies is one construction on the
cores with the radii added, proved once for the family (``safe_distance.safe_distance``'s
``radius_a``, ``radius_b``; ``kernel.geometry._envelope``, ``_exact``; ``_bounds``):

- exact signed distance = the cores' distance - (R_a + R_b) (a point at distance d from a convex set
  C lies at d - R from C swept by a disc of radius R, and the penetration depths add the same way);
- the envelope: eq. (8)'s beta and gamma (the half sides of the bounding box of the offsets at which
  the cores overlap) grown by R_a + R_b, which is the bounding box of the offsets at which the rounded
  bodies overlap, so eq. (9) and the power mean of eq. (10) bound them as they bound rectangles;
- the culling bound: ``safe_distance_bound``'s proof with the same constant added to beta and gamma;
- the half extent (the radius about the centre that holds the body): the core's half diagonal + R.

So a shape of this family is only what differs: its rounding radius as a function of its extents,
its drawing (an outline in the body frame) and its validation. ``register`` refuses one without
a part. A shape outside the family (an ellipse, a polygon) would need compiled pair functions of
its own; none is built.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["Shape", "get", "names", "outline_at", "radius_of", "register"]


@dataclass(frozen=True)
class Shape:
    """A registered body shape.

    name: how ``Obstacle.shape`` and ``Arm.link_shapes`` call it.
    radius: ``(length, width) -> R`` [m], its rounding radius, ``0 <= R <= min(length, width) / 2``.
    outline: ``(length, width) -> (k, 2)`` points [m] of its boundary in the body frame (x along the
    length axis), counter-clockwise: what the renderer fills.
    check: ``(what, length, width, angle) -> None``, raising ``ValueError`` naming ``what`` and the field
    when the extents or angle are not this shape's (a circle's length must equal its width).
    resize: ``(length, width, s_length, s_width) -> (length, width)``, the body scaled by the two factors
    (``WorldRanges``' per-episode sizes) and still of this shape; default: each extent by its factor.
    oriented: whether its angle means anything (a circle's does not, and stays 0 when randomized).
    """

    name: str
    radius: Callable[[float, float], float]
    outline: Callable[[float, float], np.ndarray]
    check: Callable[[str, float, float, float], None]
    resize: Callable[[float, float, float, float], tuple[float, float]] = (
        lambda length, width, s_length, s_width: (length * s_length, width * s_width))
    oriented: bool = True


_REGISTRY: dict[str, Shape] = {}
_PARTS = ("radius", "outline", "check")


def register(shape: Shape) -> Shape:
    """Add a shape to the table (its code is its position in ``names()``). Refused: a name already
    taken, or a part that is missing or not callable (the error names the part)."""
    if not isinstance(shape, Shape):
        raise TypeError(f"register takes a Shape, got {type(shape).__name__}")
    if not (isinstance(shape.name, str) and shape.name):
        raise ValueError(f"a shape's name must be a non-empty string, got {shape.name!r}")
    for part in _PARTS:
        if not callable(getattr(shape, part, None)):
            raise ValueError(f"shape {shape.name!r} has no {part!r} part (a callable): a shape needs {_PARTS}")
    if shape.name in _REGISTRY:
        raise ValueError(f"a shape named {shape.name!r} is registered already")
    _REGISTRY[shape.name] = shape
    return shape


def names() -> tuple[str, ...]:
    """Every registered shape's name, in registration order (the index is the shape code)."""
    return tuple(_REGISTRY)


def get(name: str) -> Shape:
    """The registered shape called ``name``; a ``ValueError`` listing the registered names otherwise."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown shape {name!r}; registered: {names()}") from None


def radius_of(name: str, length: float, width: float) -> float:
    """The rounding radius of a body of shape ``name`` and extents (length, width) [m], checked to lie in
    [0, min(length, width) / 2]."""
    R = float(get(name).radius(length, width))
    if not (0.0 <= R <= 0.5 * min(length, width)):
        raise ValueError(f"shape {name!r} gave the rounding radius {R!r} for extents ({length!r}, {width!r}); it "
                         f"must lie in [0, min(length, width) / 2]")
    return R


def outline_at(name: str, center, angle: float, length: float, width: float) -> np.ndarray:
    """A body's outline [m], (k, 2): shape ``name``'s drawing (in the body frame) placed at its pose, centre
    (2,) [m] and angle [rad] (a rectangle: its 4 corners, in ``safety.rectangle_corners``' order)."""
    local = np.asarray(get(name).outline(float(length), float(width)), dtype=float)
    c, s = math.cos(angle), math.sin(angle)
    return np.asarray(center, dtype=float) + local @ np.array([[c, s], [-s, c]])


def _arc(cx: float, start: float, R: float, n: int) -> np.ndarray:
    t = start + np.linspace(0.0, math.pi, n)
    return np.stack([cx + R * np.cos(t), R * np.sin(t)], axis=-1)


def _no_check(what, length, width, angle):
    return None


def _circle_check(what, length, width, angle):
    if length != width:
        raise ValueError(f"{what}: a circle's length and width are its diameter and must be equal, got length "
                         f"{length!r} and width {width!r} (Obstacle.circle(center, radius))")
    if angle != 0.0:
        raise ValueError(f"{what}: a circle has no orientation: its angle must be 0, got {angle!r}")


def _capsule_check(what, length, width, angle):
    if not length > width:
        raise ValueError(f"{what}: a capsule's segment (length - width) must be > 0, a degenerate segment is a "
                         f"circle; got length {length!r} and width {width!r} (Obstacle.capsule(start, end, radius))")


def _disc_outline(length, width):
    t = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
    return 0.5 * length * np.stack([np.cos(t), np.sin(t)], axis=-1)


def _capsule_outline(length, width):
    R, h = 0.5 * width, 0.5 * (length - width)
    return np.concatenate([_arc(h, -0.5 * math.pi, R, 16), _arc(-h, 0.5 * math.pi, R, 16)])


register(Shape("rectangle", lambda length, width: 0.0,
               lambda length, width: 0.5 * np.array([[-length, -width], [length, -width], [length, width],
                                                     [-length, width]]), _no_check))
register(Shape("circle", lambda length, width: 0.5 * length, _disc_outline, _circle_check,
               lambda length, width, s_length, s_width: (length * s_length, width * s_length), oriented=False))
# a capsule's segment scales by the first factor, its radius by the second: it stays a capsule
register(Shape("capsule", lambda length, width: 0.5 * width, _capsule_outline, _capsule_check,
               lambda length, width, s_length, s_width: ((length - width) * s_length + width * s_width,
                                                         width * s_width)))
