"""Exact rectangle geometry (apf_envs.safety) against shapely on random cases."""

import numpy as np
import pytest
import shapely  # the dev extra installs it; a missing shapely fails, never skips

from apf_envs.safety import (
    contact_distance,
    pair_distance,
    point_rectangle_distance,
    rectangle_corners,
    rectangle_distance,
)

N_PAIRS = 4000
WALL = (6.0, 0.05)


def _random_sizes(rng, n, wall_fraction=0.2):
    size = np.stack([rng.uniform(0.3, 1.5, n), rng.uniform(0.05, 0.2, n)], axis=-1)
    size[rng.random(n) < wall_fraction] = WALL
    return size


def _random_pairs(rng, n):
    """Rectangle pairs, about half of them overlapping; walls on either side."""
    size_a = _random_sizes(rng, n)
    size_b = _random_sizes(rng, n)
    angle_a = rng.uniform(-np.pi, np.pi, n)
    angle_b = rng.uniform(-np.pi, np.pi, n)
    center_a = rng.uniform(-1.0, 1.0, (n, 2))
    # Offset scaled by the pair's extent so that overlaps and near misses both occur.
    reach = 0.5 * (size_a[:, 0] + size_b[:, 0])
    direction = rng.uniform(-np.pi, np.pi, n)
    dist = reach * rng.uniform(0.0, 0.9, n)
    center_b = center_a + dist[:, None] * np.stack([np.cos(direction), np.sin(direction)], -1)
    # Some exact-touching-free parallel cases (axis-aligned corners of the SAT).
    par = rng.random(n) < 0.1
    angle_b[par] = angle_a[par] + rng.choice([0.0, np.pi / 2, np.pi], par.sum())
    return center_a, angle_a, size_a, center_b, angle_b, size_b


def _polygons(center, angle, size):
    c = rectangle_corners(center, angle, size)
    return shapely.polygons(np.concatenate([c, c[..., :1, :]], axis=-2))


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(20240601)
    args = _random_pairs(rng, N_PAIRS)
    pa = _polygons(*args[:3])
    pb = _polygons(*args[3:])
    return args, pa, pb


def test_corners_counter_clockwise_and_match_size():
    rng = np.random.default_rng(1)
    center = rng.normal(size=(50, 2))
    angle = rng.uniform(-np.pi, np.pi, 50)
    size = _random_sizes(rng, 50)
    c = rectangle_corners(center, angle, size)
    assert c.shape == (50, 4, 2)
    x, y = c[..., 0], c[..., 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, axis=-1)
    np.testing.assert_allclose(signed_area, size[:, 0] * size[:, 1], rtol=1e-12)
    np.testing.assert_allclose(c.mean(axis=-2), center, atol=1e-12)
    edge = np.linalg.norm(c[:, 1] - c[:, 0], axis=-1)
    np.testing.assert_allclose(edge, size[:, 0], rtol=1e-12)
    # The length axis is along the rotated x-axis.
    np.testing.assert_allclose(
        (c[:, 1] - c[:, 0]) / edge[:, None], np.stack([np.cos(angle), np.sin(angle)], -1),
        atol=1e-12,
    )


def test_rectangle_distance_against_shapely(pairs):
    args, pa, pb = pairs
    d = rectangle_distance(*args)
    ref = shapely.distance(pa, pb)
    inter = shapely.intersects(pa, pb)
    disjoint = d > 1e-9
    overlap = d < -1e-9
    assert disjoint.sum() > 500 and overlap.sum() > 500
    np.testing.assert_allclose(d[disjoint], ref[disjoint], rtol=0, atol=1e-9)
    assert not inter[disjoint].any()
    assert inter[overlap].all()
    assert np.all(ref[overlap] == 0.0)


def test_rectangle_distance_symmetric_and_broadcasts(pairs):
    args, _, _ = pairs
    ca, aa, sa, cb, ab, sb = args
    np.testing.assert_allclose(rectangle_distance(cb, ab, sb, ca, aa, sa),
                               rectangle_distance(*args), atol=1e-12)
    # Broadcasting: one rectangle against a (4, 5) batch.
    cb2 = cb[:20].reshape(4, 5, 2)
    d = rectangle_distance(ca[0], aa[0], sa[0], cb2, ab[:20].reshape(4, 5),
                           sb[:20].reshape(4, 5, 2))
    loop = [rectangle_distance(ca[0], aa[0], sa[0], cb[i], ab[i], sb[i]) for i in range(20)]
    assert d.shape == (4, 5)
    np.testing.assert_allclose(d.ravel(), loop, atol=0)


def _sat_reference(args):
    """Independent SAT in the test: per-axis overlaps and axes (n, 4, 2)."""
    ca, aa, sa, cb, ab, sb = args
    axes = np.stack(
        [np.stack([np.cos(aa), np.sin(aa)], -1), np.stack([-np.sin(aa), np.cos(aa)], -1),
         np.stack([np.cos(ab), np.sin(ab)], -1), np.stack([-np.sin(ab), np.cos(ab)], -1)], 1)
    pa = rectangle_corners(ca, aa, sa)
    pb = rectangle_corners(cb, ab, sb)
    proj_a = np.einsum("nkd,nvd->nkv", axes, pa)
    proj_b = np.einsum("nkd,nvd->nkv", axes, pb)
    up = proj_a.max(-1) - proj_b.min(-1)  # push b along +n by this much
    down = proj_b.max(-1) - proj_a.min(-1)  # push b along -n by this much
    return axes, up, down


def test_penetration_depth_is_minimum_translation(pairs):
    args, pa, pb = pairs
    d = rectangle_distance(*args)
    overlap = d < -1e-9
    sub = tuple(x[overlap] for x in args)
    depth = -d[overlap]
    axes, up, down = _sat_reference(sub)
    need = np.minimum(up, down)
    k = np.argmin(need, axis=-1)
    idx = np.arange(len(k))
    np.testing.assert_allclose(depth, need[idx, k], atol=1e-12)
    sign = np.where(up[idx, k] <= down[idx, k], 1.0, -1.0)
    move = sign[:, None] * axes[idx, k]
    ca, aa, sa, cb, ab, sb = sub
    poly_a = pa[overlap]
    # Translating b by the depth (+1e-7) along the best SAT axis separates it ...
    moved = _polygons(cb + (depth + 1e-7)[:, None] * move, ab, sb)
    assert not shapely.intersects(poly_a, moved).any()
    # ... and by slightly less than the depth in any direction does not (minimality).
    rng = np.random.default_rng(7)
    for _ in range(8):
        th = rng.uniform(-np.pi, np.pi, len(depth))
        v = np.stack([np.cos(th), np.sin(th)], -1)
        still = _polygons(cb + (depth * (1 - 1e-6) - 1e-9)[:, None] * v, ab, sb)
        assert shapely.intersects(poly_a, still).all()
    short = _polygons(cb + (depth * (1 - 1e-6) - 1e-9)[:, None] * move, ab, sb)
    assert shapely.intersects(poly_a, short).all()


def test_contact_distance_touches_per_shapely(pairs):
    args, _, _ = pairs
    ca, aa, sa, _, ab, sb = args
    rng = np.random.default_rng(11)
    direction = rng.uniform(-np.pi, np.pi, len(aa))
    t = contact_distance(aa, sa, ab, sb, direction)
    assert np.all(np.isfinite(t)) and np.all(t > 0)
    u = np.stack([np.cos(direction), np.sin(direction)], -1)
    poly_a = _polygons(ca, aa, sa)
    inside = _polygons(ca + (t * (1 - 1e-7))[:, None] * u, ab, sb)
    outside = _polygons(ca + (t * (1 + 1e-7))[:, None] * u, ab, sb)
    assert shapely.intersects(poly_a, inside).all()
    assert not shapely.intersects(poly_a, outside).any()
    # And it agrees with rectangle_distance: touching at t*, sign changes across it.
    assert np.all(rectangle_distance(ca, aa, sa, ca + (t * (1 + 1e-7))[:, None] * u, ab, sb) > 0)
    assert np.all(rectangle_distance(ca, aa, sa, ca + (t * (1 - 1e-7))[:, None] * u, ab, sb) < 0)
    np.testing.assert_allclose(
        rectangle_distance(ca, aa, sa, ca + t[:, None] * u, ab, sb), 0.0, atol=1e-9)


def test_contact_distance_axis_aligned():
    # Two 1 x 0.1 links, parallel: end to end at 1.0, side by side at 0.1.
    assert contact_distance(0.0, [1.0, 0.1], 0.0, [1.0, 0.1], 0.0) == pytest.approx(1.0)
    assert contact_distance(0.0, [1.0, 0.1], 0.0, [1.0, 0.1], np.pi / 2) == pytest.approx(0.1)
    # Crossed: half-length + half-width.
    assert contact_distance(0.0, [1.0, 0.1], np.pi / 2, [1.0, 0.1], 0.0) == pytest.approx(0.55)


def _random_points(rng, n):
    center = rng.uniform(-1, 1, (n, 2))
    angle = rng.uniform(-np.pi, np.pi, n)
    size = _random_sizes(rng, n)
    local = rng.uniform(-1.4, 1.4, (n, 2)) * 0.5 * size + rng.normal(0, 0.05, (n, 2))
    c, s = np.cos(angle), np.sin(angle)
    point = center + local[:, :1] * np.stack([c, s], -1) + local[:, 1:] * np.stack([-s, c], -1)
    return point, center, angle, size, local


def test_point_rectangle_distance_against_shapely():
    rng = np.random.default_rng(3)
    point, center, angle, size, _ = _random_points(rng, 5000)
    d = point_rectangle_distance(point, center, angle, size)
    poly = _polygons(center, angle, size)
    pts = shapely.points(point)
    outside_ref = shapely.distance(pts, poly)
    inside_ref = shapely.distance(pts, shapely.get_exterior_ring(poly))
    out = d > 1e-9
    ins = d < -1e-9
    assert out.sum() > 1000 and ins.sum() > 1000
    np.testing.assert_allclose(d[out], outside_ref[out], atol=1e-9, rtol=0)
    np.testing.assert_allclose(d[ins], -inside_ref[ins], atol=1e-9, rtol=0)
    assert np.all(outside_ref[ins] == 0.0)


def test_point_rectangle_gradient_finite_differences():
    rng = np.random.default_rng(5)
    point, center, angle, size, local = _random_points(rng, 3000)
    d, g = point_rectangle_distance(point, center, angle, size, return_grad=True)
    assert g.shape == point.shape
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, atol=1e-12)
    # Away from the kinks: the boundary and, inside, the medial axis |d1| == |d2|.
    d1 = np.abs(local[:, 0]) - 0.5 * size[:, 0]
    d2 = np.abs(local[:, 1]) - 0.5 * size[:, 1]
    smooth = (np.abs(d) > 1e-4) & ((d > 0) | (np.abs(d1 - d2) > 1e-4))
    h = 1e-6
    fd = np.empty_like(g)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd[:, k] = (point_rectangle_distance(point + e, center, angle, size)
                    - point_rectangle_distance(point - e, center, angle, size)) / (2 * h)
    err = np.abs(fd - g)[smooth]
    assert smooth.sum() > 2500
    assert err.max() < 1e-6, err.max()
    # At ties the returned vector is still a unit normal of a nearest edge or corner.
    d_t, g_t = point_rectangle_distance([0.0, 0.0], [0.0, 0.0], 0.0, [1.0, 1.0], return_grad=True)
    assert d_t == pytest.approx(-0.5) and np.linalg.norm(g_t) == pytest.approx(1.0)
    d_c, g_c = point_rectangle_distance([0.5, 0.5], [0.0, 0.0], 0.0, [1.0, 1.0], return_grad=True)
    assert d_c == 0.0 and np.linalg.norm(g_c) == pytest.approx(1.0)


def test_pair_distance_is_rectangle_distance_per_pair_with_batch_axes():
    rng = np.random.default_rng(5)
    centers, angles = rng.uniform(-1, 1, (3, 6, 2)), rng.uniform(-np.pi, np.pi, (3, 6))
    sizes = rng.uniform(0.1, 1.0, (6, 2))
    pairs = np.array([[0, 1], [2, 5], [3, 4], [1, 5]])
    got = pair_distance(centers, angles, sizes, pairs)
    assert got.shape == (3, 4)
    for t in range(3):
        for k, (a, b) in enumerate(pairs):
            want = rectangle_distance(centers[t, a], angles[t, a], sizes[a], centers[t, b], angles[t, b], sizes[b])
            assert got[t, k] == want


def test_pair_distance_trim_cuts_body_a_at_its_joint_end_as_shapely_does():
    """A trimmed pair (a mounted first link against its mount) measures the rectangle from
    ``trim`` to ``l`` along body a's axis: checked against shapely's polygons of that piece."""
    rng = np.random.default_rng(9)
    n = 2000
    centers, angles = rng.uniform(-0.5, 0.5, (n, 2, 2)), rng.uniform(-np.pi, np.pi, (n, 2))
    sizes = np.array([[1.0, 0.15], [0.475, 0.2]])
    trim = np.array([0.075])
    got = pair_distance(centers, angles, sizes, [[0, 1]], trim)[:, 0]
    joint = centers[:, 0] - 0.5 * sizes[0, 0] * np.stack([np.cos(angles[:, 0]), np.sin(angles[:, 0])], -1)
    axis = np.stack([np.cos(angles[:, 0]), np.sin(angles[:, 0])], -1)
    piece = _polygons(joint + (0.075 + 0.5 * 0.925) * axis, angles[:, 0], np.array([0.925, 0.15]))
    other = _polygons(centers[:, 1], angles[:, 1], sizes[1])
    apart = ~shapely.intersects(piece, other)
    assert 0.2 < apart.mean() < 0.95
    np.testing.assert_allclose(got[apart], shapely.distance(piece, other)[apart], rtol=0, atol=1e-12)
    assert np.all(got[~apart] <= 0)
    untrimmed = pair_distance(centers, angles, sizes, [[0, 1]])[:, 0]
    assert np.all(got >= untrimmed - 1e-12) and np.any(got > untrimmed + 1e-3)
    with pytest.raises(ValueError, match="trim must be"):
        pair_distance(centers, angles, sizes, [[0, 1]], [1.0])
