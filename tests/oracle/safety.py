"""Exact rectangle and circle geometry for auditing the shield (independent of Eq. (10)), and
the clearance floor the shield's Lyapunov bound certifies (DESIGN.md section 3).

Rectangles are given by a centre ``(..., 2)`` [m], an angle ``(...)`` [rad] of the length
axis, and a size ``(..., 2) = (length, width)`` [m]; circles by a centre and a radius [m].
All functions are vectorised numpy and broadcast over arbitrary leading axes.
"""

from __future__ import annotations

import numpy as np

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


def _segment_distance2(points, start, edge):
    """Squared distance from points (..., P, 1, 2) to segments start + t edge (..., 1, S, 2)."""
    d = points - start
    t = np.clip(np.sum(d * edge, axis=-1) / np.sum(edge * edge, axis=-1), 0.0, 1.0)
    r = d - t[..., None] * edge
    return np.sum(r * r, axis=-1)


def rectangle_distance(center_a, angle_a, size_a, center_b, angle_b, size_b):
    """Exact signed distance between two rectangles [m]: the Euclidean distance between them when
    disjoint; minus the penetration depth (minimum translation distance, from the separating-axis
    theorem over the 4 edge normals) when they overlap; 0 when touching. Shape (...)."""
    center_a = np.asarray(center_a, dtype=float)
    center_b = np.asarray(center_b, dtype=float)
    angle_a = np.asarray(angle_a, dtype=float)
    angle_b = np.asarray(angle_b, dtype=float)
    size_a = np.asarray(size_a, dtype=float)
    size_b = np.asarray(size_b, dtype=float)

    n, h = _sat(angle_a, size_a, angle_b, size_b)
    d = center_b - center_a
    # Overlap of the two projections on each axis; the minimum over the 4 edge normals is
    # the penetration depth (convex polygons: the MTD is along an edge normal).
    overlap = h - np.abs(np.sum(n * d[..., None, :], axis=-1))
    depth = np.min(overlap, axis=-1)

    ca = rectangle_corners(center_a, angle_a, size_a)
    cb = rectangle_corners(center_b, angle_b, size_b)
    ea = np.roll(ca, -1, axis=-2) - ca
    eb = np.roll(cb, -1, axis=-2) - cb
    # Disjoint convex polygons: the closest pair involves a vertex of one and an edge of the other.
    d2 = np.minimum(
        np.min(_segment_distance2(ca[..., :, None, :], cb[..., None, :, :], eb[..., None, :, :]),
               axis=(-2, -1)),
        np.min(_segment_distance2(cb[..., :, None, :], ca[..., None, :, :], ea[..., None, :, :]),
               axis=(-2, -1)),
    )
    return np.where(depth > 0.0, -depth, np.sqrt(d2))


def circle_rectangle_distance(center, radius, rect_center, rect_angle, rect_size):
    """Exact signed distance between a circle (centre (..., 2) [m], radius (...) [m]) and a
    rectangle [m], shape (...): ``point_rectangle_distance(center, rect) - radius``. The disc is
    the set of points within ``radius`` of its centre, so the distance between the two sets is
    the centre's distance to the rectangle less the radius when positive; when negative, minus
    the penetration depth (the minimum translation: the centre's signed distance to the
    rectangle's boundary, plus the radius)."""
    return point_rectangle_distance(center, rect_center, rect_angle, rect_size) - np.asarray(radius, dtype=float)


def pair_distance(centers, angles, sizes, pairs, trim=None, shapes=None):
    """``rectangle_distance`` of body pairs: centers (..., B, 2) [m], angles (..., B) [rad],
    sizes (B, 2) (length, width) [m], pairs (P, 2) body indices; returns (..., P) [m].

    trim: None or (P,) [m], a length cut from body a of each pair at its start (joint) end
    before measuring: the rectangle from ``trim`` to ``l`` along the link (``Scene.audit_pairs``
    uses it to leave a mounted first link's joint housing out of its pair with the mount).
    shapes: None (every body a rectangle) or (B,) shape codes (``Scene.body_shapes``: 0
    rectangle, 1 circle of diameter ``sizes[k, 0]``); a pair whose body b is a circle is
    measured by ``circle_rectangle_distance`` (body a is a rectangle: a link).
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
    d = rectangle_distance(center_a, angle_a, size_a, centers[..., b, :], angles[..., b], sizes[b])
    if shapes is not None:
        shapes = np.asarray(shapes)
        if shapes.shape != (len(sizes),):
            raise ValueError(f"shapes must be None or ({len(sizes)},) shape codes, got shape {shapes.shape}")
        if np.any(shapes[a] != 0):
            raise ValueError("body a of every pair must be a rectangle (a link); a circle goes as body b")
        circ = np.flatnonzero(shapes[b] == 1)
        if len(circ):
            d[..., circ] = circle_rectangle_distance(centers[..., b[circ], :], 0.5 * sizes[b[circ], 0],
                                                     center_a[..., circ, :], angle_a[..., circ], size_a[circ])
    return d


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
    from the nearest boundary point outward; any valid subgradient at ties)."""
    point = np.asarray(point, dtype=float)
    center = np.asarray(center, dtype=float)
    angle = np.asarray(angle, dtype=float)
    size = np.asarray(size, dtype=float)
    e1, e2 = _axes(angle)
    rel = point - center
    q1 = np.sum(rel * e1, axis=-1)
    q2 = np.sum(rel * e2, axis=-1)
    d1 = np.abs(q1) - 0.5 * size[..., 0]
    d2 = np.abs(q2) - 0.5 * size[..., 1]
    o1 = np.maximum(d1, 0.0)
    o2 = np.maximum(d2, 0.0)
    outside = np.hypot(o1, o2)
    inside = np.minimum(np.maximum(d1, d2), 0.0)
    dist = outside + inside
    if not return_grad:
        return dist
    s1 = np.where(q1 >= 0.0, 1.0, -1.0)
    s2 = np.where(q2 >= 0.0, 1.0, -1.0)
    out = outside > 0.0
    safe = np.where(out, outside, 1.0)
    axis1 = d1 >= d2  # inside or on the boundary: the nearest edge's outward normal
    g1 = np.where(out, o1 / safe, np.where(axis1, 1.0, 0.0)) * s1
    g2 = np.where(out, o2 / safe, np.where(axis1, 0.0, 1.0)) * s2
    grad = g1[..., None] * e1 + g2[..., None] * e2
    return dist, grad


def certified_floor(r, rho, V_bar):
    """The clearance a bound ``V <= V_bar`` certifies (DESIGN.md section 3), [m]:
    ``D - r >= sqrt(r^2 + X) - r`` with ``X = ((r + rho)^2 - r^2) / (1 + sqrt(V_bar))``.

    From eq. (7): ``V <= V_bar`` means ``(R^2 - D^2) / (D^2 - r^2) <= sqrt(V_bar)`` inside the
    range (R = r + rho), i.e. ``D^2 >= r^2 + X``. A measured ``D - r`` below this floor is a bug.
    """
    r = np.asarray(r, dtype=float)
    X = ((r + rho) ** 2 - r * r) / (1.0 + np.sqrt(V_bar))
    return np.sqrt(r * r + X) - r
