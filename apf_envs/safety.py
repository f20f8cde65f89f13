"""Exact rectangle and circle geometry for auditing the shield (independent of Eq. (10)), and
the clearance floor the shield's Lyapunov bound certifies (DESIGN.md section 3).

Rectangles are given by a centre ``(..., 2)`` [m], an angle ``(...)`` [rad] of the length
axis, and a size ``(..., 2) = (length, width)`` [m]; circles by a centre and a radius [m].
All functions broadcast over arbitrary leading axes. The exact distances and the certified
floor are the compiled kernel's own (``kernel.rect_distance``, ``_point_rectangle``,
``_certified_floor``), which the envs' audit runs on every step; the plain numpy versions they
replaced are the tests' oracle (``tests/oracle/safety.py``), next to shapely.
"""

from __future__ import annotations

import numpy as np

from . import kernel
from . import shapes as _shapes
from ._bounds import _with_radius

__all__ = [
    "certified_floor",
    "circle_rectangle_distance",
    "contact_distance",
    "pair_distance",
    "point_rectangle_distance",
    "rectangle_corners",
    "rectangle_distance",
]

# Corner signs in the rectangle frame, counter-clockwise.
_CORNER_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def _axes(angle):
    """Unit length axis ``e1`` and width axis ``e2``, each (..., 2)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def rectangle_corners(center, angle, size):
    """Corners of the rectangle, (..., 4, 2) [m], counter-clockwise, starting at the
    (-length/2, -width/2) corner of its own frame."""
    center = np.asarray(center, dtype=float)
    angle = np.asarray(angle, dtype=float)
    size = np.asarray(size, dtype=float)
    e1, e2 = _axes(angle)
    half = 0.5 * size
    hx = half[..., None, 0] * _CORNER_SIGNS[:, 0]  # (..., 4)
    hy = half[..., None, 1] * _CORNER_SIGNS[:, 1]
    return (
        center[..., None, :] + hx[..., None] * e1[..., None, :] + hy[..., None] * e2[..., None, :]
    )


def _support(n, e1, e2, size):
    """Support function h(n) = (l/2)|n.e1| + (w/2)|n.e2| of a centred rectangle; n (..., k, 2)."""
    return 0.5 * (
        size[..., None, 0] * np.abs(np.sum(n * e1[..., None, :], axis=-1))
        + size[..., None, 1] * np.abs(np.sum(n * e2[..., None, :], axis=-1))
    )


def _sat(angle_a, size_a, angle_b, size_b):
    """The 4 edge normals (..., 4, 2) [a's e1, e2, b's e1, e2] and h_A(n) + h_B(n) (..., 4)."""
    e1a, e2a = _axes(angle_a)
    e1b, e2b = _axes(angle_b)
    n = np.stack(np.broadcast_arrays(e1a, e2a, e1b, e2b), axis=-2)
    return n, _support(n, e1a, e2a, size_a) + _support(n, e1b, e2b, size_b)


def _flat(batch, *pairs):
    """Each (array, trailing shape) broadcast to ``batch`` and flattened to (B, ...), contiguous."""
    return [np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), batch + tail).reshape((-1,) + tail))
            for a, tail in pairs]


def rectangle_distance(center_a, angle_a, size_a, center_b, angle_b, size_b, radius_a=0.0, radius_b=0.0):
    """Exact signed distance between two rectangles [m]: the Euclidean distance between them when
    disjoint; minus the penetration depth (minimum translation distance, from the separating-axis
    theorem over the 4 edge normals) when they overlap; 0 when touching. Shape (...), all inputs
    broadcasting. The kernel's ``rect_distance`` over the batch (the envs' exact audit).

    radius_a, radius_b (...) [m]: rounded bodies (``apf_envs.shapes``: each its core, the size less
    2 radius, swept by a disc of that radius): the cores' signed distance less radius_a + radius_b,
    exact for both signs (the distance to a set swept by a disc, and the penetration depth into it,
    change by the radius: ``kernel.geometry._exact``)."""
    ra, rb = np.asarray(radius_a, dtype=float), np.asarray(radius_b, dtype=float)
    parts = [np.asarray(a, dtype=float) for a in (center_a, angle_a, size_a, center_b, angle_b, size_b)]
    batch = np.broadcast_shapes(parts[0].shape[:-1], parts[1].shape, parts[2].shape[:-1], parts[3].shape[:-1],
                                parts[4].shape, parts[5].shape[:-1], ra.shape, rb.shape)
    parts[2], parts[5] = _with_radius(parts[2], ra), _with_radius(parts[5], rb)
    flat = _flat(batch, *zip(parts, ((2,), (), (3,), (2,), (), (3,))))
    out = np.empty(flat[0].shape[0])
    kernel.rectangle_distance_batch(*flat, out)
    return out.reshape(batch)[()]  # [()]: a scalar for scalar inputs


def circle_rectangle_distance(center, radius, rect_center, rect_angle, rect_size):
    """Exact signed distance between a circle (centre (..., 2) [m], radius (...) [m]) and a
    rectangle [m], shape (...): ``point_rectangle_distance(center, rect) - radius``. The disc is
    the set of points within ``radius`` of its centre, so the distance between the two sets is
    the centre's distance to the rectangle less the radius when positive; when negative, minus
    the penetration depth (the minimum translation: the centre's signed distance to the
    rectangle's boundary, plus the radius)."""
    return point_rectangle_distance(center, rect_center, rect_angle, rect_size) - np.asarray(radius, dtype=float)


def pair_distance(centers, angles, sizes, pairs, trim=None, shapes=None, radii=None):
    """``rectangle_distance`` of body pairs: centers (..., B, 2) [m], angles (..., B) [rad],
    sizes (B, 2) (length, width) [m], pairs (P, 2) body indices; returns (..., P) [m].

    trim: None or (P,) [m], a length cut from body a of each pair at its start (joint) end
    before measuring: the rectangle from ``trim`` to ``l`` along the link (``Scene.audit_pairs``
    uses it to leave a mounted first link's joint housing out of its pair with the mount).
    shapes: None (every body a rectangle) or (B,) shape codes (``Scene.body_shapes``: indices into
    ``apf_envs.shapes.names()``, 0 rectangle, 1 circle of diameter ``sizes[k, 0]``, 2 capsule of
    width 2 R); radii: None or (B,) rounding radii [m] (``Scene.body_radii``) in their place. A
    pair is then measured as rounded bodies (``rectangle_distance``'s radii).
    """
    a, b = np.asarray(pairs, dtype=np.intp).reshape(-1, 2).T
    size_a, center_a, angle_a = sizes[a], centers[..., a, :], angles[..., a]
    if trim is not None:
        trim = np.asarray(trim, dtype=float)
        if trim.shape != a.shape or np.any(trim < 0) or np.any(trim >= size_a[:, 0]):
            raise ValueError(f"trim must be ({len(a)},), each in [0, length of body a), got {trim!r}")
        axis = np.stack([np.cos(angle_a), np.sin(angle_a)], axis=-1)
        center_a = center_a + 0.5 * trim[:, None] * axis
        size_a = size_a - np.stack([trim, np.zeros_like(trim)], axis=-1)
    if shapes is not None and radii is not None:
        raise ValueError("pass shapes or radii, not both")
    R = np.zeros(len(sizes))
    if shapes is not None:
        shapes = np.asarray(shapes)
        if shapes.shape != (len(sizes),):
            raise ValueError(f"shapes must be None or ({len(sizes)},) shape codes, got shape {shapes.shape}")
        R = np.array([_shapes.radius_of(_shapes.names()[int(c)], *sizes[k]) for k, c in enumerate(shapes)])
    elif radii is not None:
        R = np.asarray(radii, dtype=float)
        if R.shape != (len(sizes),):
            raise ValueError(f"radii must be None or ({len(sizes)},) rounding radii [m], got shape {R.shape}")
    if np.any(np.all(sizes[a] - 2.0 * R[a, None] == 0.0, axis=-1)):
        raise ValueError("body a of every pair must have a core that is not a point (a link); a circle goes as body b")
    return rectangle_distance(center_a, angle_a, size_a, centers[..., b, :], angles[..., b], sizes[b], R[a], R[b])


def contact_distance(angle_a, size_a, angle_b, size_b, direction):
    """Exact centre distance along the unit direction angle `direction` [rad] (the direction
    from a's centre to b's centre) at which the two rectangles touch: the exit distance of the
    ray from the origin along that direction from the Minkowski sum A (+) (-B), which is the
    intersection of the half-planes n.x <= h_A(n) + h_B(n) over the 4 edge normals of each
    rectangle (+/-), with h_rect(n) = (l/2)|n.e1| + (w/2)|n.e2| the support function.
    Shape (...); ``inf`` never occurs (the normals span the plane)."""
    angle_a = np.asarray(angle_a, dtype=float)
    angle_b = np.asarray(angle_b, dtype=float)
    size_a = np.asarray(size_a, dtype=float)
    size_b = np.asarray(size_b, dtype=float)
    direction = np.asarray(direction, dtype=float)
    n, h = _sat(angle_a, size_a, angle_b, size_b)
    u = np.stack([np.cos(direction), np.sin(direction)], axis=-1)
    nu = np.abs(np.sum(n * u[..., None, :], axis=-1))  # +n and -n: the active one has n.u > 0
    with np.errstate(divide="ignore"):
        t = np.where(nu > 0.0, h / np.where(nu > 0.0, nu, 1.0), np.inf)
    return np.min(t, axis=-1)


def point_rectangle_distance(point, center, angle, size, return_grad=False):
    """Exact signed distance from a point to a rectangle (negative inside: minus the distance to the
    boundary). With return_grad=True also returns d(distance)/d(point), (..., 2) (the unit vector
    from the nearest boundary point outward; any valid subgradient at ties). The kernel's
    ``_point_rectangle`` over the batch (the sphere shield's obstacle distance)."""
    parts = [np.asarray(a, dtype=float) for a in (point, center, angle, size)]
    batch = np.broadcast_shapes(parts[0].shape[:-1], parts[1].shape[:-1], parts[2].shape, parts[3].shape[:-1])
    flat = _flat(batch, *zip(parts, ((2,), (2,), (), (2,))))
    out = np.empty((flat[0].shape[0], 3))
    kernel.point_rectangle_batch(*flat, out)
    dist = out[:, 0].reshape(batch)[()]
    return (dist, out[:, 1:].reshape(batch + (2,))) if return_grad else dist


def certified_floor(r, rho, V_bar):
    """The clearance a bound ``V <= V_bar`` certifies (DESIGN.md section 3), [m]:
    ``D - r >= sqrt(r^2 + X) - r`` with ``X = ((r + rho)^2 - r^2) / (1 + sqrt(V_bar))``.

    From eq. (7): ``V <= V_bar`` means ``(R^2 - D^2) / (D^2 - r^2) <= sqrt(V_bar)`` inside the
    range (R = r + rho), i.e. ``D^2 >= r^2 + X``. A measured ``D - r`` below this floor is a bug.
    """
    return kernel.certified_floor_ufunc(np.asarray(r, dtype=float), np.asarray(rho, dtype=float),
                                        np.asarray(V_bar, dtype=float))
