"""The smooth safe distance of eqs. (8)-(10) (apf_envs.safe_distance): gradients, symmetry,
conservativeness against exact geometry (apf_envs.safety), the eps -> 0, delta -> inf limit."""

import os

import numpy as np
import pytest

from apf_envs.safe_distance import safe_distance, safe_distance_and_grad, safe_distance_bound
from apf_envs.safety import contact_distance, rectangle_distance

N = 100_000 if os.environ.get("APF_ENVS_FAST_TESTS") != "1" else 20_000
WALL = (6.0, 0.05)
PAPER = dict(eps=0.02, delta=8.0)


def _cases(rng, n, wall_fraction=0.0, d_range=(0.05, 5.0), special_fraction=0.0):
    """Random rectangle pairs: sizes 0.05-2 m, any angles, centre distance in d_range.

    Returns (p_a, phi_a, size_a, p_b, phi_b, size_b, psi) with psi the direction a -> b.
    ``special_fraction`` of the cases get relative angles that are multiples of pi/2 and
    directions that are multiples of pi/4 of a's axis, where the octagon is degenerate.
    """
    size_a = rng.uniform(0.05, 2.0, (n, 2))
    size_b = rng.uniform(0.05, 2.0, (n, 2))
    size_a[rng.random(n) < wall_fraction] = WALL
    size_b[rng.random(n) < wall_fraction] = WALL
    phi_a = rng.uniform(-np.pi, np.pi, n)
    phi_b = rng.uniform(-np.pi, np.pi, n)
    psi = rng.uniform(-np.pi, np.pi, n)
    sp = rng.random(n) < special_fraction
    phi_b[sp] = phi_a[sp] + 0.5 * np.pi * rng.integers(-2, 3, sp.sum())
    psi[sp] = phi_a[sp] + 0.25 * np.pi * rng.integers(-4, 5, sp.sum())
    dist = rng.uniform(*d_range, n)
    p_a = rng.uniform(-2.0, 2.0, (n, 2))
    p_b = p_a + dist[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    return p_a, phi_a, size_a, p_b, phi_b, size_b, psi


# --------------------------------------------------------------------------- gradients


def _fd(f, args, i, k, h, five_point):
    """Derivative of f(*args) w.r.t. component k of argument i (k None: scalar angle)."""

    def shifted(step):
        a = list(args)
        x = np.array(a[i], dtype=float, copy=True)
        if k is None:
            x = x + step
        else:
            x[..., k] += step
        a[i] = x
        return f(*a)

    if five_point:
        return (-shifted(2 * h) + 8 * shifted(h) - 8 * shifted(-h) + shifted(-2 * h)) / (12 * h)
    return (shifted(h) - shifted(-h)) / (2 * h)


@pytest.mark.parametrize(
    "eps, delta, h, five_point",
    [
        (0.02, 8.0, 1e-6, False),  # the paper's values
        (0.1, 50.0, 1e-6, False),
        # Curvature ~ size/eps^2 makes the 3-point truncation error ~1e-5 here; the
        # 5-point stencil removes it.
        (1e-3, 2.0, 1e-5, True),
    ],
)
def test_gradient_matches_finite_differences(eps, delta, h, five_point):
    rng = np.random.default_rng(101)
    p_a, phi_a, size_a, p_b, phi_b, size_b, _ = _cases(rng, 2000, wall_fraction=0.1)
    args = (p_a, phi_a, size_a, p_b, phi_b, size_b)
    r, dpa, dfa, dpb, dfb = safe_distance_and_grad(*args, eps=eps, delta=delta)
    np.testing.assert_array_equal(r, safe_distance(*args, eps=eps, delta=delta))

    def f(*a):
        return safe_distance(*a, eps=eps, delta=delta)

    worst = 0.0
    for name, analytic, i, k in [
        ("dr_dp_a.x", dpa[:, 0], 0, 0), ("dr_dp_a.y", dpa[:, 1], 0, 1),
        ("dr_dphi_a", dfa, 1, None),
        ("dr_dp_b.x", dpb[:, 0], 3, 0), ("dr_dp_b.y", dpb[:, 1], 3, 1),
        ("dr_dphi_b", dfb, 4, None),
    ]:
        fd = _fd(f, args, i, k, h, five_point)
        rel = np.abs(analytic - fd) / (1.0 + np.abs(fd))
        worst = max(worst, rel.max())
        assert rel.max() < 1e-6, (name, rel.max())
    # Measured (2000 cases): 3.4e-8 for (0.02, 8); 1.3e-8 (0.1, 50); 6.6e-9 (1e-3, 2).
    assert worst < 1e-6
    np.testing.assert_array_equal(dpb, -dpa)


def test_gradient_smooth_across_min_max_switch():
    # varrho_ab == varrho_ba exactly: equal sizes, phi_a = psi + x, phi_b = psi - x.
    psi, x = 0.3, 0.4
    args = ([0.0, 0.0], psi + x, [1.0, 0.1], [0.8 * np.cos(psi), 0.8 * np.sin(psi)], psi - x,
            [1.0, 0.1])
    r, dpa, dfa, dpb, dfb = safe_distance_and_grad(*args, **PAPER)

    def f(*a):
        return safe_distance(*a, **PAPER)

    h = 1e-6
    assert dfa == pytest.approx(_fd(f, args, 1, None, h, False), rel=1e-7, abs=1e-9)
    assert dfb == pytest.approx(_fd(f, args, 4, None, h, False), rel=1e-7, abs=1e-9)
    for k in range(2):
        assert dpa[k] == pytest.approx(_fd(f, args, 0, k, h, False), rel=1e-7, abs=1e-9)


def test_coincident_centres_are_finite():
    out = safe_distance_and_grad([0.3, 0.2], 0.1, [1.0, 0.1], [0.3, 0.2], 1.2, [0.5, 0.2])
    for x in out:
        assert np.all(np.isfinite(x))
    assert out[0] > 0


# --------------------------------------------------------------------------- symmetry, shapes


def test_symmetric_in_a_and_b():
    rng = np.random.default_rng(7)
    p_a, phi_a, size_a, p_b, phi_b, size_b, _ = _cases(rng, 5000, wall_fraction=0.1,
                                                       special_fraction=0.1)
    r, dpa, dfa, dpb, dfb = safe_distance_and_grad(p_a, phi_a, size_a, p_b, phi_b, size_b)
    s, dpb2, dfb2, dpa2, dfa2 = safe_distance_and_grad(p_b, phi_b, size_b, p_a, phi_a, size_a)
    np.testing.assert_allclose(s, r, rtol=1e-12, atol=0)
    np.testing.assert_allclose(dpa2, dpa, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dfa2, dfa, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dfb2, dfb, rtol=1e-9, atol=1e-12)


def test_broadcasting_matches_loop():
    rng = np.random.default_rng(3)
    p_a = rng.uniform(-1, 1, (5, 3, 2))
    phi_a = rng.uniform(-np.pi, np.pi, (5, 3))
    size_a = np.array([1.0, 0.15])  # broadcast
    p_b = np.array([0.4, -0.2])  # broadcast
    phi_b = 0.7  # scalar
    size_b = rng.uniform(0.05, 2.0, (5, 1, 2))  # broadcast along axis 1
    out = safe_distance_and_grad(p_a, phi_a, size_a, p_b, phi_b, size_b)
    r = safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b)
    assert r.shape == (5, 3)
    assert [o.shape for o in out] == [(5, 3), (5, 3, 2), (5, 3), (5, 3, 2), (5, 3)]
    for i in range(5):
        for j in range(3):
            one = safe_distance_and_grad(p_a[i, j], phi_a[i, j], size_a, p_b, phi_b, size_b[i, 0])
            assert np.ndim(one[0]) == 0 and np.shape(one[1]) == (2,)
            # Equal up to rounding (numpy's vector and scalar loops may differ in the last ulp).
            assert r[i, j] == pytest.approx(one[0], rel=1e-14)
            for full, single in zip(out, one):
                np.testing.assert_allclose(full[i, j], single, rtol=1e-13, atol=1e-15)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(eps=0.0), "eps must be a finite number > 0"),
        (dict(eps=-1), "eps must be a finite number > 0, got -1"),
        (dict(eps=float("nan")), "eps"),
        (dict(eps=float("inf")), "eps"),
        (dict(eps=np.array([0.1, 0.2])), "eps"),
        (dict(eps="0.1"), "eps"),
        (dict(delta=0.0), "delta must be a finite number > 0"),
        (dict(delta=-8.0), "delta"),
        (dict(delta=float("nan")), "delta"),
        (dict(size_a=[1.0, 0.0]), "size_a must hold finite lengths and widths > 0"),
        (dict(size_b=[-1.0, 0.1]), "size_b"),
        (dict(size_b=[np.nan, 0.1]), "size_b"),
        (dict(size_a=[np.inf, 0.1]), "size_a"),
        (dict(size_a=[1.0, 0.1, 0.2]), "size_a must have a last axis of length 2"),
        (dict(p_b=[1.0, 0.1, 0.2]), "p_b"),
    ],
)
@pytest.mark.parametrize("func", [safe_distance, safe_distance_and_grad])
def test_bad_input_raises(func, kwargs, match):
    args = dict(p_a=[0.0, 0.0], phi_a=0.0, size_a=[1.0, 0.1], p_b=[1.0, 1.0], phi_b=0.5,
                size_b=[0.5, 0.1], eps=0.02, delta=8.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        func(**args)


def test_bound_bad_input_raises():
    with pytest.raises(ValueError, match="eps"):
        safe_distance_bound([1.0, 0.1], [1.0, 0.1], eps=0.0)
    with pytest.raises(ValueError, match="size_b"):
        safe_distance_bound([1.0, 0.1], [1.0, -0.1])
    with pytest.raises(ValueError, match="delta"):
        safe_distance_bound([1.0, 0.1], [1.0, 0.1], delta=-1.0)


# --------------------------------------------------------------------------- exact geometry


@pytest.fixture(scope="module")
def many_cases():
    """N cases, a 6 m x 0.05 m wall as either rectangle in about 1 case in 5 each."""
    rng = np.random.default_rng(2024)
    return _cases(rng, N, wall_fraction=0.2, special_fraction=0.1)


@pytest.mark.slow
@pytest.mark.parametrize("eps, delta", [(0.02, 8.0), (1e-3, 2.0), (0.1, 50.0), (1e-4, 1e3)])
def test_conservative_against_exact_geometry(many_cases, eps, delta):
    p_a, phi_a, size_a, p_b, phi_b, size_b, psi = many_cases
    r = safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=eps, delta=delta)
    t_star = contact_distance(phi_a, size_a, phi_b, size_b, psi)
    margin = r - t_star
    # Measured minimum (N = 1e5): 5.0e-3 m for (0.02, 8); 7.2e-5 (1e-3, 2); 4.1e-3 (0.1, 50);
    # 1.2e-5 (1e-4, 1e3).
    assert margin.min() >= -1e-12, margin.min()
    # Any centre distance D > r, along the same direction, leaves the rectangles disjoint.
    rng = np.random.default_rng(5)
    u = np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    for factor in (1.0 + 1e-12, 1.0 + rng.uniform(0.0, 0.01, len(r))):
        d = rectangle_distance(p_a, phi_a, size_a, p_a + (r * factor)[:, None] * u, phi_b, size_b)
        assert d.min() > 0.0, d.min()
    # And the random centres of the cases themselves: D > r => disjoint.
    D = np.linalg.norm(p_b - p_a, axis=-1)
    far = D > r
    assert far.sum() > 0.1 * len(r)
    assert np.all(rectangle_distance(p_a, phi_a, size_a, p_b, phi_b, size_b)[far] > 0.0)


@pytest.mark.slow
def test_bound_is_upper_bound(many_cases):
    p_a, phi_a, size_a, p_b, phi_b, size_b, _ = many_cases
    for eps, delta in [(0.02, 8.0), (1e-3, 2.0), (0.1, 50.0)]:
        r = safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=eps, delta=delta)
        bound = safe_distance_bound(size_a, size_b, eps)
        bound_d = safe_distance_bound(size_a, size_b, eps, delta=delta)
        assert np.all(bound_d <= bound)
        # Measured (N = 1e5): max r / bound 0.96 (0.02, 8), 0.996 (1e-3, 2), 0.90 (0.1, 50).
        assert np.all(r <= bound_d), (r / bound_d).max()
    # Adversarial: a thin link against a wall near its own corner directions (where the
    # eps-rounding bulges most), over many relative angles.
    dphi = np.linspace(-np.pi, np.pi, 721)
    a = np.linspace(-np.pi, np.pi, 2001)
    DPHI, A = np.meshgrid(dphi, a, indexing="ij")
    for sa, sb in [((1.0, 0.1), WALL), (WALL, (1.0, 0.1)), ((0.3, 0.05), (0.3, 0.05))]:
        r = safe_distance([0.0, 0.0], DPHI, sa, np.stack([np.cos(A), np.sin(A)], -1), 0.0, sb,
                          **PAPER)
        assert np.all(r <= safe_distance_bound(sa, sb, PAPER["eps"], delta=PAPER["delta"]))


@pytest.mark.slow
def test_tends_to_exact_contact_distance(many_cases):
    p_a, phi_a, size_a, p_b, phi_b, size_b, psi = (x[:10_000] for x in many_cases)
    t_star = contact_distance(phi_a, size_a, phi_b, size_b, psi)

    def max_rel_error(eps, delta):
        r = safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=eps, delta=delta)
        return np.max(np.abs(r - t_star) / t_star)

    # Measured: 7.0e-5 (the power-mean factor 2^(1/delta) - 1 = 6.9e-5 dominates).
    assert max_rel_error(1e-7, 1e4) < 1e-3
    # Measured: 6.2, 0.60, 6.0e-2, 6.0e-3, 7.7e-4, 1.8e-4.
    errors = [max_rel_error(10.0 ** -k, 4.0**k) for k in range(1, 7)]
    assert all(e1 < e0 for e0, e1 in zip(errors, errors[1:])), errors


def test_compiled_array_api_equals_the_numpy_oracle():
    """safe_distance(_and_grad), the circle envelope, eq. (7), the exact distances and the
    certified floor run the kernel's primitives; the numpy versions they replaced
    (tests/oracle/) agree to 1e-12 with broadcasting batch axes and scalar inputs."""
    from apf_envs import safety
    from apf_envs.safe_distance import circle_safe_distance_and_grad
    from apf_envs.shield import avoidance_potential
    from tests.oracle import safe_distance as osd
    from tests.oracle import safety as osf
    from tests.oracle import shield as osh

    rng = np.random.default_rng(12)
    pa, pb = rng.normal(size=(40, 3, 2)), rng.normal(size=(3, 2))
    fa, fb = rng.uniform(-np.pi, np.pi, (40, 3)), rng.uniform(-np.pi, np.pi)
    sa, sb = rng.uniform(0.05, 1.5, (40, 3, 2)), np.array([6.0, 0.05])
    cases = [(safe_distance_and_grad(pa, fa, sa, pb, fb, sb), osd.safe_distance_and_grad(pa, fa, sa, pb, fb, sb)),
             (circle_safe_distance_and_grad(pa, fa, sa, pb, 0.2),
              osd.circle_safe_distance_and_grad(pa, fa, sa, pb, 0.2)),
             ((safety.rectangle_distance(pa, fa, sa, pb, fb, sb),), (osf.rectangle_distance(pa, fa, sa, pb, fb, sb),)),
             (safety.point_rectangle_distance(pa, pb, fb, sb, return_grad=True),
              osf.point_rectangle_distance(pa, pb, fb, sb, return_grad=True)),
             ((safety.certified_floor(sa[..., 0], 0.25, 7.0),), (osf.certified_floor(sa[..., 0], 0.25, 7.0),))]
    D = rng.uniform(0.31, 1.0, (40, 3))
    cases.append((avoidance_potential(D, 0.3, 0.25), osh.avoidance_potential(D, 0.3, 0.25)))
    for got, want in cases:
        for g, w in zip(got, want):
            assert np.shape(g) == np.shape(w)
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
    assert np.ndim(safe_distance(pa[0, 0], fa[0, 0], sa[0, 0], pb[0], fb, sb)) == 0
