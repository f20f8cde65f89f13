"""Shield gradients, pair bookkeeping and the Lyapunov balance of the closed loop (6)."""

import numpy as np
import pytest

from apf_envs.integrate import Simulator
from apf_envs.scene import Arm, Obstacle, Scene, paper_scene
from apf_envs.safety import certified_floor
from apf_envs.shield import APFShield, SphereShield, avoidance_potential, sphere_cover
from tests.oracle import shield as oracle


def mixed_scene():
    """Three arms of 2, 3 and 4 links close together, a floor and a post: many active pairs."""
    arms = (
        Arm(base=(-0.6, 0.1), lengths=(0.5, 0.4), widths=(0.1, 0.08), masses=(1.0, 0.7), mount=0),
        Arm(base=(0.0, 0.1), lengths=(0.4, 0.4, 0.3), widths=(0.12, 0.1, 0.08), masses=(1.2, 1.0, 0.5), mount=0),
        Arm(base=(0.7, 0.1), lengths=(0.5, 0.3, 0.3, 0.2), widths=(0.1,) * 4, masses=(1.0, 0.8, 0.6, 0.4), mount=0),
    )
    obstacles = (Obstacle((0.0, 0.05), 0.0, 4.0, 0.1), Obstacle((0.3, 1.2), 0.4, 0.3, 0.2))
    return Scene(arms=arms, obstacles=obstacles, rho=0.25,
                 stiffness=((5, 4), (6, 5, 4), (6, 5, 4, 3)), damping=((3, 3), (3, 3, 3), (3, 3, 3, 3)))


def safe_configurations(shield, rng, count, min_active=1):
    """Random configurations with every guarded gap > 0.02 m and some pairs in range."""
    out = []
    while len(out) < count:
        q = rng.uniform(-np.pi, np.pi, shield.scene.nq)
        q[np.cumsum((0,) + shield.scene.dofs[:-1])] = rng.uniform(0.3, np.pi - 0.3, len(shield.scene.arms))
        res = shield(q)
        if res.gap.min() > 0.02 and res.active >= min_active:
            out.append(q)
    return out


@pytest.mark.parametrize("cls", [APFShield, SphereShield])
def test_torque_is_minus_gradient_of_potential(cls):
    shield = cls(mixed_scene())
    rng = np.random.default_rng(1)
    h = 1e-6
    for q in safe_configurations(shield, rng, 15, min_active=2):
        res = shield(q)
        fd = np.empty_like(q)
        for k in range(q.size):
            e = np.zeros_like(q)
            e[k] = h
            fd[k] = -(shield(q + e).potential - shield(q - e).potential) / (2 * h)
        scale = max(1.0, np.abs(fd).max())
        np.testing.assert_allclose(res.torque, fd, atol=2e-6 * scale)


def test_batch_evaluation_matches_single():
    shield = APFShield(mixed_scene())
    rng = np.random.default_rng(5)
    qs = np.stack(safe_configurations(shield, rng, 6))
    batch = shield(qs.reshape(2, 3, -1))
    for k, q in enumerate(qs):
        single = shield(q)
        np.testing.assert_allclose(batch.torque.reshape(6, -1)[k], single.torque, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batch.potential.reshape(6)[k], single.potential, rtol=1e-12)


def column_scene():
    """The paper's scene with a round column (radius 0.15 m at (1.0, 2.0), as tests/test_circle.py)."""
    base = paper_scene()
    return Scene(arms=base.arms, obstacles=base.obstacles + (Obstacle.circle((1.0, 2.0), 0.15),), goals=base.goals,
                 initial=base.initial, stiffness=base.stiffness, damping=base.damping, name="paper_column")


@pytest.mark.parametrize("scene_fn", [paper_scene, column_scene])
@pytest.mark.parametrize("cls", [APFShield, SphereShield])
def test_evaluate_equals_the_numpy_oracle(scene_fn, cls):
    """``evaluate`` (the kernel's ``shield_batch``) equals the numpy eq. (6b) of
    tests/oracle/shield.py over a (4, 50) batch: the same shapes and dtypes (one state too);
    gap and r to 1e-12 at every state, penetrating ones included; W, tau_avoid (norm-wise
    relative, 1e-12) and the active count where every term is at D - r >= 0.02 (the states an
    integrator accepts). At D <= r the oracle counts a term as active, the kernel only terms
    with V > 0."""
    scene = scene_fn()
    shield = cls(scene)
    rng = np.random.default_rng(21)
    q = np.empty((4, 50, scene.nq))
    q[:2] = rng.uniform(-np.pi, np.pi, q[:2].shape)
    q[2:] = scene.flat(scene.initial) + 0.4 * rng.standard_normal(q[2:].shape)
    for qs in (q, q[2, 0]):
        out, ref = shield.evaluate(shield.kinematics(qs)), oracle.evaluate(shield, oracle.kinematics(scene, qs))
        assert [np.shape(x) for x in out] == [np.shape(x) for x in ref]
        assert [np.asarray(x).dtype for x in out] == [np.asarray(x).dtype for x in ref]
        assert [type(x) for x in out] == [type(x) for x in ref]
    np.testing.assert_allclose(out.gap, ref.gap, rtol=0, atol=1e-12)
    out, ref = shield.evaluate(shield.kinematics(q)), oracle.evaluate(shield, oracle.kinematics(scene, q))
    np.testing.assert_allclose(out.gap, ref.gap, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.r, ref.r, rtol=0, atol=1e-12)
    safe = np.all(ref.gap >= 0.02, axis=-1)
    assert safe.sum() >= 20 and np.any(ref.active[safe] > 0) and not safe.all()
    for k in zip(*np.nonzero(safe)):
        scale = 1.0 + np.max(np.abs(ref.torque[k]))
        assert np.max(np.abs(out.torque[k] - ref.torque[k])) / scale < 1e-12
        assert abs(out.potential[k] - ref.potential[k]) / (1.0 + ref.potential[k]) < 1e-12
    np.testing.assert_array_equal(out.active[safe], ref.active[safe])
    assert np.all(out.active <= ref.active)


def test_avoidance_potential_shape_and_derivatives():
    r, rho = 0.3, 0.25
    D = np.linspace(0.3001, 0.8, 500)
    V, dV_dD, dV_dr = avoidance_potential(D, r, rho)
    assert np.all(V[D >= r + rho] == 0) and np.all(V[D < r + rho] > 0)
    assert np.all(np.diff(V[D < r + rho]) < 0)  # decreasing in D inside the range
    assert V[0] > 1e5
    h = 1e-7
    fd_D = (avoidance_potential(D + h, r, rho)[0] - avoidance_potential(D - h, r, rho)[0]) / (2 * h)
    np.testing.assert_allclose(dV_dD, fd_D, rtol=1e-5, atol=1e-6)
    fd_r = (avoidance_potential(D, r + h, rho)[0] - avoidance_potential(D, r - h, rho)[0]) / (2 * h)
    np.testing.assert_allclose(dV_dr, fd_r, rtol=1e-5, atol=1e-6)


def test_sphere_cover_covers_the_rectangle():
    rng = np.random.default_rng(0)
    for l, w, n in [(1.0, 0.15, 4), (0.5, 0.15, 3), (1.0, 0.1, 4), (0.5, 0.1, 3), (0.7, 0.3, 1)]:
        offsets, radius = sphere_cover(l, w, n)
        pts = rng.uniform([-l / 2, -w / 2], [l / 2, w / 2], (20000, 2))
        pts = np.vstack((pts, [[l / 2, w / 2], [-l / 2, -w / 2]]))
        d = np.min(np.hypot(pts[:, None, 0] - offsets[None], pts[:, None, 1]), axis=1)
        assert d.max() <= radius + 1e-12
        # and no smaller radius would: the corner is exactly on the end sphere
        assert np.isclose(d.max(), radius)


def test_paper_sphere_radii_fall_short_of_covering():
    """DESIGN.md 2b: Table I's 0.112 m and 0.097 m three-sphere radii do not quite cover."""
    assert sphere_cover(0.5, 0.15, 3)[1] > 0.112
    assert sphere_cover(0.5, 0.1, 3)[1] > 0.097
    assert sphere_cover(1.0, 0.15, 4)[1] < 0.146


@pytest.mark.parametrize("shield", ["apf", "spheres"])
def test_lyapunov_balance_reference(shield):
    """Closed loop (6) on the reference integrator: L(t) + int dq^T B dq dt = L(0) (impedance, fixed
    target) and 1/2 dq^T M dq + W is conserved with zero torque, with the shield pushing hard."""
    scene = mixed_scene()
    sim_probe = APFShield(scene) if shield == "apf" else SphereShield(scene)
    q0 = safe_configurations(sim_probe, np.random.default_rng(11), 1, min_active=3)[0]
    rng = np.random.default_rng(12)
    dq0 = rng.normal(0, 1.5, scene.nq)
    for control in ("impedance", "torque"):
        sim = Simulator(scene, shield=shield, control=control, integrator="reference", ctrl_dt=0.05, sim_dt=0.05)
        sim.reset(q0, dq0)
        target = q0 + rng.normal(0, 0.8, scene.nq) if control == "impedance" else np.zeros(scene.nq)
        L0 = sim.lyapunov(target)
        worst, active = 0.0, 0
        for _ in range(8):
            sim.step(target)
            worst = max(worst, abs(sim.lyapunov(target) - L0 - sim.supplied))
            active = max(active, int(sim.current_terms.shield.active))
        assert active >= 2, "the test must exercise the shield"
        assert worst / L0 < 1e-7, (control, worst, L0)


def test_certified_floor_inverts_the_potential():
    """At the distance where V = V_bar exactly, the floor equals D - r; closer means V > V_bar."""
    rng = np.random.default_rng(2)
    r = rng.uniform(0.05, 3.0, 1000)
    rho = 0.25
    D = r + rng.uniform(1e-4, rho * 0.999, 1000)
    V_bar = avoidance_potential(D, r, rho)[0]
    np.testing.assert_allclose(certified_floor(r, rho, V_bar), D - r, rtol=1e-9, atol=1e-12)
    closer = r + 0.5 * (D - r)
    assert np.all(avoidance_potential(closer, r, rho)[0] > V_bar)
