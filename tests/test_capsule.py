"""The capsule (a stadium: a segment with a radius), as an obstacle and as a link shape: the shape
table's parts, the rounded-body envelope checked conservative on 1e5 random pairs against exact
geometry (shapely, and the kernel's exact distance held to it), a mutant envelope that must fail the
same check, its gradient and culling bound, the bad input, and env runs with capsules in the paper's
scene."""

import dataclasses
import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import shapely  # noqa: E402  (the dev extra installs it; a missing shapely fails, never skips)

from apf_envs import Obstacle, Scene, paper_scene, shapes  # noqa: E402
from apf_envs.safe_distance import safe_distance, safe_distance_and_grad, safe_distance_bound  # noqa: E402
from apf_envs.safety import pair_distance, rectangle_distance  # noqa: E402

N = 100_000  # vectorized: the 1e5 cases take well under a second
BAR = Obstacle.capsule((0.8, 2.05), (1.2, 1.95), 0.08, name="bar")


def capsule_scene():
    """The paper's scene with a capsule bar in both arms' reach and arm 0's links capsules."""
    base = paper_scene(joint_limits=False)
    arms = (dataclasses.replace(base.arms[0], link_shapes="capsule"),) + base.arms[1:]
    return Scene(arms=arms, obstacles=base.obstacles + (BAR,), goals=base.goals, initial=base.initial,
                 stiffness=base.stiffness, damping=base.damping, name="paper_capsule")


def _bodies(rng, n, kind):
    """n random bodies of one kind: sizes (n, 2) and rounding radii (n,)."""
    if kind == "rectangle":
        size = rng.uniform(0.05, 1.5, (n, 2))
        return size, np.zeros(n)
    if kind == "circle":
        R = rng.uniform(0.02, 0.6, n)
        return np.stack([2 * R, 2 * R], -1), R
    W = rng.uniform(0.02, 0.6, n)  # capsule: segment 0.01 to 1.5 m
    return np.stack([W + rng.uniform(0.01, 1.5, n), W], -1), 0.5 * W


def _cases(rng, n, kind_a, kind_b):
    size_a, ra = _bodies(rng, n, kind_a)
    size_b, rb = _bodies(rng, n, kind_b)
    phi_a = rng.uniform(-np.pi, np.pi, n)
    phi_b = np.zeros(n) if kind_b == "circle" else rng.uniform(-np.pi, np.pi, n)
    p_a = rng.uniform(-2.0, 2.0, (n, 2))
    psi = rng.uniform(-np.pi, np.pi, n)
    return p_a, phi_a, size_a, ra, phi_b, size_b, rb, np.stack([np.cos(psi), np.sin(psi)], -1)


def _core_geometry(p, phi, size, R):
    """A shapely geometry of a body's core: a polygon, a segment or a point."""
    lc, wc = size[0] - 2 * R, size[1] - 2 * R
    e1, e2 = np.array([math.cos(phi), math.sin(phi)]), np.array([-math.sin(phi), math.cos(phi)])
    if wc > 1e-15:
        pts = [p + sx * 0.5 * lc * e1 + sy * 0.5 * wc * e2 for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        return shapely.Polygon(pts)
    if lc > 1e-15:
        return shapely.LineString([p - 0.5 * lc * e1, p + 0.5 * lc * e1])
    return shapely.Point(p)


def _shapely_distance(p_a, phi_a, size_a, ra, p_b, phi_b, size_b, rb):
    """The exact distance of two rounded bodies by shapely: the cores' distance less the radii (0 or less
    where the cores meet, reported as 0 - radii)."""
    return shapely.distance(_core_geometry(p_a, phi_a, size_a, ra), _core_geometry(p_b, phi_b, size_b, rb)) - ra - rb


PAIRS = [("rectangle", "capsule"), ("capsule", "capsule"), ("capsule", "rectangle"), ("capsule", "circle")]


@pytest.mark.parametrize("kind_a,kind_b", PAIRS)
def test_rounded_envelope_is_conservative_on_1e5_pairs(kind_a, kind_b):
    """b's centre on the envelope, D = r(psi) in a random direction psi (r depends on the centres only
    through it): the bodies never overlap. The kernel's exact distance on all 1e5, shapely on 3,000."""
    rng = np.random.default_rng(PAIRS.index((kind_a, kind_b)))
    p_a, phi_a, size_a, ra, phi_b, size_b, rb, u = _cases(rng, N, kind_a, kind_b)
    r = safe_distance(p_a, phi_a, size_a, p_a + u, phi_b, size_b, radius_a=ra, radius_b=rb)
    p_b = p_a + r[:, None] * u
    d = rectangle_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, ra, rb)
    assert d.min() >= -1e-12, d.min()
    for k in range(3000):
        want = _shapely_distance(p_a[k], phi_a[k], size_a[k], ra[k], p_b[k], phi_b[k], size_b[k], rb[k])
        assert want >= -1e-9
        assert d[k] == pytest.approx(want, abs=1e-9)
    # not vacuous: the envelope is close to contact somewhere (the smallest clearance on it is small)
    assert np.quantile(d, 0.01) < 0.02 * np.median(np.hypot(*size_a.T))
    if kind_b != "circle":
        # and it is the capsule's: tighter than the envelope of its bounding rectangle (R = 0) in 99 % of the
        # directions, and never looser by more than eps's rounding (measured: 0.18 %, in 0.016 % of them)
        r_rect = safe_distance(p_a, phi_a, size_a, p_a + u, phi_b, size_b)
        assert np.all(r <= r_rect * 1.002 + 1e-12)
        assert np.mean(r < r_rect - 1e-6) > 0.99


def test_a_mutant_envelope_without_the_radii_fails_the_same_check():
    """Eq. (10) of the cores alone (the radii left out of beta and gamma) lets the capsules overlap on
    its boundary: the conservativeness check above has the power to catch a wrong envelope."""
    rng = np.random.default_rng(3)
    p_a, phi_a, size_a, ra, phi_b, size_b, rb, u = _cases(rng, 20_000, "rectangle", "capsule")
    core_b = size_b - 2 * rb[:, None]
    core_b[:, 1] = 1e-9  # the segment, as a rectangle of no width
    r = safe_distance(p_a, phi_a, size_a, p_a + u, phi_b, core_b)
    d = rectangle_distance(p_a, phi_a, size_a, p_a + r[:, None] * u, phi_b, size_b, ra, rb)
    assert np.mean(d < -1e-6) > 0.5  # measured: 87 % of the boundary points overlap


def test_kernel_exact_distance_against_shapely_for_capsules():
    """Random poses, overlapping and apart: the kernel's exact distance equals shapely's where the cores
    are apart, and is <= -radii sum (a penetration) exactly where shapely says they meet."""
    rng = np.random.default_rng(5)
    for kind_a, kind_b in PAIRS:
        p_a, phi_a, size_a, ra, phi_b, size_b, rb, u = _cases(rng, 2000, kind_a, kind_b)
        p_b = p_a + rng.uniform(0.0, 2.0, 2000)[:, None] * u
        d = rectangle_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, ra, rb)
        for k in range(2000):
            ga = _core_geometry(p_a[k], phi_a[k], size_a[k], ra[k])
            gb = _core_geometry(p_b[k], phi_b[k], size_b[k], rb[k])
            if ga.intersects(gb):
                assert d[k] <= -(ra[k] + rb[k]) + 1e-12
            else:
                assert d[k] == pytest.approx(shapely.distance(ga, gb) - ra[k] - rb[k], abs=1e-12)


@pytest.mark.parametrize("kind_a,kind_b", PAIRS)
def test_rounded_envelope_gradient_against_finite_differences(kind_a, kind_b):
    rng = np.random.default_rng(7)
    n = 200
    p_a, phi_a, size_a, ra, phi_b, size_b, rb, u = _cases(rng, n, kind_a, kind_b)
    p_b = p_a + rng.uniform(0.5, 2.0, n)[:, None] * u
    r, dpa, dphia, dpb, dphib = safe_distance_and_grad(p_a, phi_a, size_a, p_b, phi_b, size_b, radius_a=ra,
                                                        radius_b=rb)

    def f(pa, fa, pb, fb):
        return safe_distance(pa, fa, size_a, pb, fb, size_b, radius_a=ra, radius_b=rb)

    h = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        np.testing.assert_allclose((f(p_a, phi_a, p_b + e, phi_b) - f(p_a, phi_a, p_b - e, phi_b)) / (2 * h),
                                   dpb[:, k], atol=1e-6)
        np.testing.assert_allclose(dpa[:, k], -dpb[:, k], atol=0)
    np.testing.assert_allclose((f(p_a, phi_a + h, p_b, phi_b) - f(p_a, phi_a - h, p_b, phi_b)) / (2 * h), dphia,
                               atol=1e-6)
    np.testing.assert_allclose((f(p_a, phi_a, p_b, phi_b + h) - f(p_a, phi_a, p_b, phi_b - h)) / (2 * h), dphib,
                               atol=1e-6)
    assert np.all(np.isfinite(r))


@pytest.mark.parametrize("kind_a,kind_b", PAIRS)
def test_rounded_bound_holds_on_1e5_pairs(kind_a, kind_b):
    rng = np.random.default_rng(11)
    p_a, phi_a, size_a, ra, phi_b, size_b, rb, u = _cases(rng, N, kind_a, kind_b)
    r = safe_distance(p_a, phi_a, size_a, p_a + u, phi_b, size_b, radius_a=ra, radius_b=rb)
    bound = safe_distance_bound(size_a, size_b, delta=8.0, radius_a=ra, radius_b=rb)
    assert np.all(r <= bound)
    assert np.quantile(r / bound, 0.999) > 0.6  # a bound near the largest r, not a loose one


# ----------------------------------------------------------------------------- the shape table


def test_shape_table_and_capsule_constructor():
    assert shapes.names()[:3] == ("rectangle", "circle", "capsule")
    assert BAR.shape == "capsule" and BAR.width == pytest.approx(0.16)
    assert BAR.length == pytest.approx(math.hypot(0.4, 0.1) + 0.16)
    assert BAR.angle == pytest.approx(math.atan2(-0.1, 0.4)) and BAR.rounding == pytest.approx(0.08)
    assert BAR.radius == pytest.approx(0.5 * BAR.length)  # the disc about its centre that holds it
    scene = capsule_scene()
    n = scene.n_links
    assert scene.body_shapes().tolist() == [2] * scene.arms[0].dof + [0] * (n - scene.arms[0].dof) + [0, 0, 0, 2]
    widths = scene.body_sizes()[:, 1]
    np.testing.assert_array_equal(scene.body_radii()[: scene.arms[0].dof], 0.5 * widths[: scene.arms[0].dof])
    outline = shapes.outline_at("capsule", BAR.center, BAR.angle, BAR.length, BAR.width)
    # every outline point lies on the capsule's boundary: at its radius from the segment
    seg = shapely.LineString([(0.8, 2.05), (1.2, 1.95)])
    np.testing.assert_allclose([seg.distance(shapely.Point(p)) for p in outline], 0.08, atol=1e-12)


@pytest.mark.parametrize("kwargs,match", [
    (dict(start=(0, 0), end=(1, 0), radius=0.0), "radius"),
    (dict(start=(0, 0), end=(1, 0), radius=-0.1), "radius"),
    (dict(start=(0, 0), end=(1, 0), radius=math.nan), "radius"),
    (dict(start=(0.5, 0.5), end=(0.5, 0.5), radius=0.1), "degenerate segment"),
    (dict(start=(0, 0, 0), end=(1, 0), radius=0.1), "start"),
])
def test_capsule_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Obstacle.capsule(**kwargs)


def test_shape_bad_input():
    with pytest.raises(ValueError, match="degenerate segment"):
        Obstacle((0, 0), 0.0, 0.2, 0.2, shape="capsule")
    with pytest.raises(ValueError, match="must be one of"):
        Obstacle((0, 0), 0.0, 0.2, 0.2, shape="ellipse")
    arm = paper_scene().arms[0]
    with pytest.raises(ValueError, match="link_shapes"):
        dataclasses.replace(arm, link_shapes=("capsule",))
    with pytest.raises(ValueError, match=r"link_shapes\[0\]"):
        dataclasses.replace(arm, widths=(arm.lengths[0] * 2,) + arm.widths[1:], link_shapes="capsule")
    for part in ("radius", "outline", "check"):
        parts = dict(radius=lambda length, width: 0.0, outline=lambda length, width: np.zeros((3, 2)),
                     check=lambda *a: None)
        parts[part] = None
        with pytest.raises(ValueError, match=f"no '{part}' part"):
            shapes.register(shapes.Shape("wedge", **parts))
    with pytest.raises(ValueError, match="registered already"):
        shapes.register(shapes.get("capsule"))
    assert "wedge" not in shapes.names()
    with pytest.raises(ValueError, match="radius_b"):
        safe_distance([0, 0], 0.0, [1.0, 0.2], [1, 0], 0.0, [1.0, 0.2], radius_b=0.2)


# ----------------------------------------------------------------------------- in the envs


def _exact_min(task, scene):
    return float(task._exact(task.sim.q[0], scene.pairs()).min())


def test_parallel_env_with_capsules_random_and_full_push():
    """Capsule links and a capsule bar under the APF shield: every guarded pair's D > r, and the exact
    distance (the kernel's audit, held to shapely at the closest state) stays > 0 under random actions
    and full pushes."""
    from apf_envs.envs import PlanarArmsParallelEnv

    scene = capsule_scene()
    closest, at = math.inf, None
    for control in ("impedance", "torque"):
        env = PlanarArmsParallelEnv(scene=scene, task="random", shield="apf", control=control)
        task = env._task
        env.reset(seed=3)
        for t in range(100):
            sign = 1.0 if (t // 25) % 2 == 0 else -1.0
            actions = {a: (env.action_space(a).sample() if t < 30 else sign * env.action_space(a).high)
                       for a in env.agents}
            _, _, _, _, infos = env.step(actions)
            assert np.all(task.sim.scene_gap[0] > 0.0)
            exact = _exact_min(task, scene)
            assert exact > 0.0
            if exact < closest:
                closest, at = exact, task.sim.q[0].copy()
            if not env.agents:
                break
    # the closest state, measured again by shapely over every pair
    from apf_envs.dynamics import body_poses, forward_kinematics

    kins = [forward_kinematics(arm, qi) for arm, qi in zip(scene.arms, scene.split(at))]
    centers, angles = body_poses(scene, kins)
    sizes, radii = scene.body_sizes(), scene.body_radii()
    want = min(_shapely_distance(centers[a], angles[a], sizes[a], radii[a], centers[b], angles[b], sizes[b], radii[b])
               for a, b in scene.pairs())
    assert want == pytest.approx(closest, abs=1e-9)
    print(f"closest exact distance with capsules: {closest:.4f} m")
    assert closest < 0.3


def test_capsule_pairs_in_the_exact_audit():
    """pair_distance with shape codes measures capsule pairs as rounded bodies (shapely), link capsules
    included."""
    scene = capsule_scene()
    rng = np.random.default_rng(2)
    from apf_envs.dynamics import body_poses, forward_kinematics

    sizes, radii, pairs = scene.body_sizes(), scene.body_radii(), scene.pairs()
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, scene.nq)
        kins = [forward_kinematics(arm, qi) for arm, qi in zip(scene.arms, scene.split(q))]
        centers, angles = body_poses(scene, kins)
        d = pair_distance(centers, angles, sizes, pairs, shapes=scene.body_shapes())
        np.testing.assert_array_equal(d, pair_distance(centers, angles, sizes, pairs, radii=radii))
        for k, (a, b) in enumerate(pairs):
            want = _shapely_distance(centers[a], angles[a], sizes[a], radii[a], centers[b], angles[b], sizes[b],
                                     radii[b])
            if want > 1e-12:
                assert d[k] == pytest.approx(want, abs=1e-12)
            else:
                assert d[k] <= want + 1e-12


def test_threaded_batch_equals_serial_with_capsules():
    """16 envs (the threaded loop, kernel.PARALLEL_MIN_BATCH) give each env the serial loop's result, bit
    for bit, in a scene of capsules; the crossing's goals drive the arms into each other's range."""
    from apf_envs import kernel
    from apf_envs.integrate import VecSimulator

    scene = capsule_scene()
    N = kernel.PARALLEL_MIN_BATCH
    rng = np.random.default_rng(4)
    q0 = np.tile(scene.flat(scene.initial, "initial"), (N, 1))
    goal = scene.flat(scene.goals, "goals")  # the paper's crossing: the arms meet on the way
    acts = [goal + rng.uniform(-0.5, 0.5, q0.shape) for _ in range(600)]
    vec = VecSimulator(scene, "apf", num_envs=N)
    vec.reset(q0)
    closest = np.inf
    for a in acts:
        vec.step(a)
        closest = min(closest, float(np.min(vec.scene_gap)))
    one = VecSimulator(scene, "apf", num_envs=1)
    for b in (0, 7, N - 1):
        one.reset(q0[b:b + 1])
        for a in acts:
            one.step(a[b:b + 1])
        np.testing.assert_array_equal(one.q[0], vec.q[b])
        np.testing.assert_array_equal(one.scene_gap[0], vec.scene_gap[b])
    assert closest < scene.rho  # some terms were inside their range
