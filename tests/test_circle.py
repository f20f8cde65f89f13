"""A circular obstacle (a round column): the scene's shape field, the exact rectangle-circle
distance against shapely, the circle envelope (conservative on many random cases, its gradient,
its culling bound), both shields and the compiled kernel against numpy, rendering, and env runs
with a column added to the paper's scene."""

import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import shapely  # noqa: E402  (the dev extra installs it; a missing shapely fails, never skips)

from apf_envs import Obstacle, Scene, kernel, paper_scene  # noqa: E402
from apf_envs.integrate import Simulator, VecSimulator  # noqa: E402
from apf_envs.safe_distance import (  # noqa: E402
    circle_safe_distance,
    circle_safe_distance_and_grad,
    circle_safe_distance_bound,
)
from apf_envs.safety import circle_rectangle_distance, pair_distance, rectangle_corners  # noqa: E402
from apf_envs.shield import APFShield  # noqa: E402
from tests.oracle import shield as oracle  # noqa: E402
from tests.test_kernel import numpy_rhs  # noqa: E402

N = 100_000 if os.environ.get("APF_ENVS_FAST_TESTS") != "1" else 20_000
COLUMN = Obstacle.circle((1.0, 2.0), 0.15, name="column")


def column_scene():
    """The paper's scene with a round column (radius 0.15 m at (1.0, 2.0)), in both arms' reach."""
    base = paper_scene(joint_limits=False)  # free joints: the tests draw configurations anywhere
    return Scene(arms=base.arms, obstacles=base.obstacles + (COLUMN,), goals=base.goals, initial=base.initial,
                 stiffness=base.stiffness, damping=base.damping, name="paper_column")


# ----------------------------------------------------------------------------- the scene


def test_obstacle_shape_and_circle_constructor():
    rect = Obstacle(center=(0.0, 0.0), angle=0.3, length=2.0, width=0.1)
    assert rect.shape == "rectangle" and not rect.is_circle
    assert rect.radius == pytest.approx(0.5 * math.hypot(2.0, 0.1))
    c = Obstacle.circle([1.0, 2.0], 0.25, name="col")
    assert (c.shape, c.center, c.angle, c.length, c.width, c.radius, c.name) == (
        "circle", (1.0, 2.0), 0.0, 0.5, 0.5, 0.25, "col")
    with pytest.raises(ValueError, match="shape must be one of"):
        Obstacle(center=(0, 0), angle=0, length=1, width=1, shape="disc")
    with pytest.raises(ValueError, match="length and width .* must be equal"):
        Obstacle(center=(0, 0), angle=0, length=1, width=0.5, shape="circle")
    with pytest.raises(ValueError, match="angle must be 0"):
        Obstacle(center=(0, 0), angle=0.1, length=1, width=1, shape="circle")
    with pytest.raises(ValueError, match="radius"):
        Obstacle.circle((0, 0), -1.0)
    scene = column_scene()
    n = scene.n_links
    assert scene.body_shapes().tolist() == [0] * (n + 3) + [1]
    np.testing.assert_array_equal(scene.body_sizes()[-1], [0.3, 0.3])
    # the column is paired with every link, and audited through the same pairs
    col = n + 3
    assert sorted(scene.pairs()[scene.pairs()[:, 1] == col, 0].tolist()) == list(range(n))
    assert np.count_nonzero(scene.audit_pairs()[0][:, 1] == col) == n
    assert scene.body_names()[-1] == "column"


# ----------------------------------------------------------------------------- exact geometry


def _circle_cases(rng, n):
    """Link rectangles (0.05-2 m sides, any angle) and circles (radius 0.02-1 m) at centre
    distances that give overlaps, near misses and far cases."""
    size = rng.uniform(0.05, 2.0, (n, 2))
    phi = rng.uniform(-np.pi, np.pi, n)
    p = rng.uniform(-2.0, 2.0, (n, 2))
    R = rng.uniform(0.02, 1.0, n)
    psi = rng.uniform(-np.pi, np.pi, n)
    reach = 0.5 * np.hypot(size[:, 0], size[:, 1]) + R
    dist = reach * rng.uniform(0.0, 1.6, n)
    c = p + dist[:, None] * np.stack([np.cos(psi), np.sin(psi)], -1)
    return p, phi, size, c, R, psi


def test_circle_rectangle_distance_against_shapely():
    rng = np.random.default_rng(11)
    p, phi, size, c, R, _ = _circle_cases(rng, 3000)
    d = circle_rectangle_distance(c, R, p, phi, size)
    corners = rectangle_corners(p, phi, size)
    rects = shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))
    discs = shapely.buffer(shapely.points(c), R, quad_segs=256)
    ref = shapely.distance(rects, discs)
    # The 1024-gon is inside the disc, its edges within R (1 - cos(pi / 1024)) of it.
    tol = R * (1.0 - math.cos(math.pi / 1024)) + 1e-12
    out = d > 0
    assert out.mean() > 0.3 and (~out).mean() > 0.3
    assert np.all(np.abs(d[out] - ref[out]) <= tol[out])
    assert np.all(ref[~out] == 0.0)
    assert np.all(shapely.intersects(rects, discs)[~out] | (d[~out] > -tol[~out]))
    # penetration depth: the centre moved by -d along the outward normal just touches
    inside = d < -1e-6
    np.testing.assert_array_less(0, shapely.area(shapely.intersection(rects[inside], discs[inside])))
    # pair_distance with shapes: body b the circle, trims kept
    centers = np.stack([p[:50], c[:50]], axis=1)
    angles = np.stack([phi[:50], np.zeros(50)], axis=1)
    for k in range(50):
        sizes = np.array([size[k], [2 * R[k], 2 * R[k]]])
        got = pair_distance(centers[k], angles[k], sizes, [[0, 1]], shapes=[0, 1])[0]
        assert got == pytest.approx(d[k], abs=1e-14)
        trimmed = pair_distance(centers[k], angles[k], sizes, [[0, 1]], [0.3 * size[k, 0]], shapes=[0, 1])[0]
        axis = np.array([math.cos(phi[k]), math.sin(phi[k])])
        want = circle_rectangle_distance(c[k], R[k], p[k] + 0.15 * size[k, 0] * axis, phi[k],
                                         [0.7 * size[k, 0], size[k, 1]])
        assert trimmed == pytest.approx(want, abs=1e-14)
    # the default (shapes=None) is unchanged: every body a rectangle
    sizes = np.array([size[0], [2 * R[0], 2 * R[0]]])
    np.testing.assert_array_equal(pair_distance(centers[0], angles[0], sizes, [[0, 1]]),
                                  pair_distance(centers[0], angles[0], sizes, [[0, 1]], shapes=[0, 0]))
    with pytest.raises(ValueError, match="body a"):
        pair_distance(centers[0], angles[0], sizes, [[1, 0]], shapes=[0, 1])


# ----------------------------------------------------------------------------- the envelope


@pytest.mark.slow
@pytest.mark.parametrize("eps", [0.02, 1e-3, 1e-6, 0.1])
def test_circle_envelope_is_conservative(eps):
    """N random link-circle cases (1e5; 2e4 with APF_ENVS_FAST_TESTS=1): D > r => exact distance > 0,
    and at D = r (1 + 1e-12) along every case's own direction, too."""
    rng = np.random.default_rng(2025)
    p, phi, size, c, R, psi = _circle_cases(rng, N)
    r = circle_safe_distance(p, phi, size, c, R, eps=eps)
    D = np.linalg.norm(c - p, axis=-1)
    far = D > r
    assert far.sum() > 0.2 * N
    exact = circle_rectangle_distance(c, R, p, phi, size)
    # Measured (N = 1e5): cases with D > r / smallest exact distance among them: 45,357 / 6.0e-3 m
    # (eps 0.02); 46,665 / 5.3e-4 m (1e-3); 46,738 / 5.9e-6 m (1e-6); 39,791 / 1.1e-2 m (0.1).
    print(f"eps={eps}: {far.sum()} of {N} cases with D > r, smallest exact distance {exact[far].min():.3e} m")
    assert np.all(exact[far] > 0.0), exact[far].min()
    u = np.stack([np.cos(psi), np.sin(psi)], -1)
    for factor in (1.0 + 1e-12, 1.0 + rng.uniform(0.0, 0.01, N)):
        assert np.all(circle_rectangle_distance(p + (r * factor)[:, None] * u, R, p, phi, size) > 0.0)
    # along each direction r is at least the exact contact distance (bisection, to 1e-15 m)
    t_exact = _contact_distance(phi, size, R, psi)
    assert np.all(r >= t_exact - 1e-12)
    # the culling bound covers every case
    assert np.all(r <= circle_safe_distance_bound(size, R, eps=eps))


def _contact_distance(phi, size, R, psi, iters=60):
    """The exact centre distance along psi at which the circle touches the rectangle (bisection
    on the exact distance, which is increasing along a ray from the centre)."""
    u = np.stack([np.cos(psi), np.sin(psi)], -1)
    lo = np.zeros_like(R)
    hi = 0.5 * np.hypot(size[:, 0], size[:, 1]) + R
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        d = circle_rectangle_distance(mid[:, None] * u, R, np.zeros(2), phi, size)
        lo, hi = np.where(d < 0, mid, lo), np.where(d < 0, hi, mid)
    return hi


def test_circle_envelope_gradient_against_finite_differences():
    rng = np.random.default_rng(12)
    p, phi, size, c, R, _ = _circle_cases(rng, 400)
    keep = np.linalg.norm(c - p, axis=-1) > 0.05  # away from coincident centres (dr/dc ~ 1/D)
    p, phi, size, c, R = p[keep], phi[keep], size[keep], c[keep], R[keep]
    eps = 0.02
    r, dr_dp, dr_dphi, dr_dc = circle_safe_distance_and_grad(p, phi, size, c, R, eps=eps)
    np.testing.assert_array_equal(r, circle_safe_distance(p, phi, size, c, R, eps=eps))
    np.testing.assert_allclose(dr_dp, -dr_dc, rtol=0, atol=0)
    h = 1e-6

    def f(p_, phi_, c_):
        return circle_safe_distance(p_, phi_, size, c_, R, eps=eps)

    fd_phi = (f(p, phi + h, c) - f(p, phi - h, c)) / (2 * h)
    scale = 1.0 + np.abs(r)
    assert np.max(np.abs(fd_phi - dr_dphi) / scale) < 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd_c = (f(p, phi, c + e) - f(p, phi, c - e)) / (2 * h)
        fd_p = (f(p + e, phi, c) - f(p - e, phi, c)) / (2 * h)
        assert np.max(np.abs(fd_c - dr_dc[:, k]) / scale) < 1e-5
        assert np.max(np.abs(fd_p - dr_dp[:, k]) / scale) < 1e-5


def test_circle_bound_tends_to_the_half_diagonal():
    size, R = np.array([[1.0, 0.1], [0.3, 0.05]]), np.array([0.15, 0.4])
    beta, gamma = 0.5 * size[:, 0] + R, 0.5 * size[:, 1] + R
    np.testing.assert_allclose(circle_safe_distance_bound(size, R, eps=1e-12), np.hypot(beta, gamma), rtol=1e-10)
    # adversarial: every direction, the bound holds and is nearly reached at the box corners
    a = np.linspace(-np.pi, np.pi, 20001)
    for (l, w), rad in zip(size, R):
        r = circle_safe_distance([0.0, 0.0], 0.0, [l, w], np.stack([np.cos(a), np.sin(a)], -1), rad, eps=0.02)
        bound = circle_safe_distance_bound([l, w], rad, eps=0.02)
        assert np.all(r <= bound) and r.max() > 0.97 * bound
    with pytest.raises(ValueError, match="radii"):
        circle_safe_distance_bound([1.0, 0.1], 0.0)


# ----------------------------------------------------------------------------- shields and kernel


def _states_near_column(scene, shield, n, rng):
    """n states (q, dq, supplied) with every term at D - r >= 0.02 and some link inside the column's
    avoidance range."""
    col = len(scene.obstacles) - 1 + scene.n_links
    near = APFShield(scene)
    circle_pairs = np.flatnonzero(scene.pairs()[:, 1] == col)
    out = []
    while len(out) < n:
        q = scene.flat(scene.initial) + 1.2 * rng.standard_normal((512, scene.nq))
        ok = np.all(shield(q).gap >= 0.02, axis=-1)
        ok &= np.any(near(q).gap[:, circle_pairs] < scene.rho, axis=-1)
        out.extend(q[ok])
    q = np.asarray(out[:n])
    return np.concatenate((q, 2.0 * rng.standard_normal((n, scene.nq)), np.zeros((n, 1))), axis=1)


@pytest.mark.parametrize("shield_name", ["apf", "spheres"])
@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_kernel_equals_numpy_with_a_column(shield_name, control):
    scene = column_scene()
    rng = np.random.default_rng(13)
    vec = VecSimulator(scene, shield_name, control=control)
    ref = Simulator(scene, shield_name, control=control, integrator="reference")
    Y = _states_near_column(scene, vec.shield, 30, rng)
    act = Y[:, : scene.nq] + 0.5 * rng.standard_normal(Y[:, : scene.nq].shape) if control == "impedance" \
        else 20 * rng.standard_normal(Y[:, : scene.nq].shape)
    N, nq, g = len(Y), scene.nq, vec.n_terms
    world = kernel.world_of(scene, vec._model, N)
    # the shape code column, then (issue 26) the speed bound and pose age, 0 for static obstacles
    assert world.obs.shape == (N, 4, kernel.OBS_COLUMNS) and world.obs[0, :, kernel.O_SHAPE].tolist() == [0, 0, 0, 1]
    assert not world.obs[..., kernel.O_SPEED:].any()
    col_terms = (vec.shield.pair_bodies[:, 1] == scene.n_links + 3)
    for cull in (False, True):
        buf = np.zeros((N, kernel.scratch_size(nq, vec._max_dof, g)))
        out = dict(DDQ=np.zeros((N, nq)), TAU=np.zeros((N, nq)), GAP=np.zeros((N, g)), RR=np.zeros((N, g)),
                   OUT=np.zeros((N, 6)))
        cfg = vec._cfg._replace(cull=cull, hdamp=0.0)
        kernel.eval_batch(vec._model, world, cfg, Y, act, buf, kernel.EvalOut(**out))
        near = 0
        for b in range(N):
            d, terms = numpy_rhs(ref, Y[b], act[b])
            sh = terms.shield
            assert np.max(np.abs(out["DDQ"][b] - d[nq:2 * nq])) / (1 + np.max(np.abs(d[nq:2 * nq]))) < 1e-12
            assert np.max(np.abs(out["TAU"][b] - sh.torque)) / (1 + np.max(np.abs(sh.torque))) < 1e-12
            assert abs(out["OUT"][b, 4] - sh.potential) / (1 + abs(sh.potential)) < 1e-12
            assert out["OUT"][b, 5] == sh.active
            ev = ~np.isnan(out["GAP"][b])
            np.testing.assert_allclose(out["GAP"][b][ev], sh.gap[ev], rtol=0, atol=1e-12)
            np.testing.assert_allclose(out["RR"][b][ev], sh.r[ev], rtol=0, atol=1e-12)
            assert np.all(sh.gap[~ev] >= scene.rho)
            near += int(np.any(sh.gap[col_terms] < scene.rho))
        assert near > 0, "some states must have column terms inside their range"
    if shield_name == "apf":
        # the circle pairs' r is the circle envelope; the sphere terms' D is |c_s - c_o| - R
        kins = vec.shield.kinematics(Y[:3, :nq])
        centers, angles = vec.shield.body_poses(kins)
        pair = np.flatnonzero(col_terms)
        a = scene.pairs()[pair, 0]
        want = circle_safe_distance(centers[:, a], angles[:, a], scene.body_sizes()[a], centers[:, [-1] * len(a)],
                                    0.15, eps=scene.eps)
        np.testing.assert_array_equal(vec.shield(Y[:3, :nq]).r[:, pair], want)
    else:
        sph = vec.shield
        c = sph.sphere_centers(sph.kinematics(Y[:3, :nq]))
        k = np.flatnonzero(sph.pair_bodies[:, 1] == scene.n_links + 3)
        s = sph._sos[k - len(sph._ssa)]
        want = np.linalg.norm(c[:, s] - np.asarray(COLUMN.center), axis=-1) - 0.15 - sph.sphere_radius[s]
        np.testing.assert_allclose(sph(Y[:3, :nq]).gap[:, k], want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("shield_name", ["apf", "spheres", None])
def test_reports_and_exact_audit_with_a_column(shield_name):
    """The simulator's reports (terms and scene pairs, culled ones recomputed) and the compiled
    exact audit (rectangle-circle exact distance, its branch and bound) against numpy."""
    scene = column_scene()
    rng = np.random.default_rng(14)
    N = 16
    vec = VecSimulator(scene, shield_name, num_envs=N)
    audit = APFShield(scene)
    Y = _states_near_column(scene, audit if shield_name is None else vec.shield, N, rng)
    vec.reset(Y[:, : scene.nq])
    vec.step(Y[:, : scene.nq] + 0.1)
    ref = Simulator(scene, shield_name, integrator="reference")
    for b in range(N):
        terms = ref.terms(vec.q[b], vec.dq[b])
        if terms.shield is not None:
            terms = terms._replace(shield=oracle.evaluate(ref.shield, oracle.kinematics(scene, vec.q[b])))
        gap, r = audit.clearance(terms.kins)
        oracle.assert_reported(vec.scene_gap[b], vec.scene_r[b], gap, r, scene.rho)
        np.testing.assert_allclose(vec.exact_scene_clearance(b)[0], gap, rtol=0, atol=1e-12)
        if terms.shield is not None:
            oracle.assert_reported(vec.gap[b], vec.r[b], terms.shield.gap, terms.shield.r, scene.rho)
    terms = vec.shield.pair_bodies if vec.shield is not None else scene.pairs()
    gap, rr = (vec.gap, vec.r) if vec.shield is not None else (vec.scene_gap, vec.scene_r)
    n_arms = len(scene.arms)
    out = np.zeros((N, n_arms, len(kernel.REPORT_COLUMNS)))
    idx = np.zeros((N, n_arms), dtype=np.int64)
    spec = kernel.audit_of(scene, terms, exact_on=True, shielded=vec.shield is not None)
    kernel.arm_report(np.ones(N, dtype=bool), vec._model, vec._world, spec,
                      kernel.AuditData(vec._y, vec.q, gap, rr, vec.shield_torque, np.ones(N), out, idx))
    pairs, trim = scene.audit_pairs()
    exact = pair_distance(*audit.body_poses(audit.kinematics(vec.q)), scene.body_sizes(), pairs, trim,
                          shapes=scene.body_shapes())
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    for i in range(n_arms):
        mine = (owner[pairs] == i).any(axis=1)
        np.testing.assert_allclose(out[:, i, kernel.EXACT], exact[:, mine].min(axis=1), rtol=0, atol=1e-12)
    col = pairs[:, 1] == scene.n_links + 3
    assert exact[:, col].min() < 0.3  # the column is close, and the audit measured it as a disc


def test_column_bounds_cull_soundly():
    scene = column_scene()
    vec = VecSimulator(scene, "apf")
    pairs = scene.pairs()
    col = pairs[:, 1] == scene.n_links + 3
    world = vec._world
    sizes = scene.body_sizes()
    np.testing.assert_array_equal(world.bound[0, col], circle_safe_distance_bound(sizes[pairs[col, 0]], 0.15))
    rng = np.random.default_rng(15)
    q = rng.uniform(-math.pi, math.pi, size=(5000, scene.nq))
    r = APFShield(scene).clearance(APFShield(scene).kinematics(q))[1]
    assert np.all(r <= world.bound[0])
    sph = VecSimulator(scene, "spheres")
    so = sph._model.so
    at_col = so[:, 1] == 3
    np.testing.assert_allclose(sph._world.so_reach[0, at_col], sph._model.s_rad[so[at_col, 0]] + 0.15, rtol=0,
                               atol=0)


# ----------------------------------------------------------------------------- rendering


def test_render_draws_the_column_as_a_disc():
    from apf_envs.render import OBSTACLE_COLOUR, Renderer, nearest_overlay

    scene = column_scene()
    renderer = Renderer(scene)
    img = renderer.frame(scene.flat(scene.initial))
    centre = np.asarray(COLUMN.center)
    for off in ([0.0, 0.0], [0.1, 0.0], [0.0, -0.1], [0.07, 0.07]):
        x, y = np.rint(renderer.world_to_pixel(centre + off)).astype(int)
        assert tuple(int(v) for v in img[y, x]) == OBSTACLE_COLOUR
    # the bounding square's corner region is not the obstacle's
    x, y = np.rint(renderer.world_to_pixel(centre + [0.13, 0.13])).astype(int)
    assert tuple(int(v) for v in img[y, x]) != OBSTACLE_COLOUR
    renderer.close()
    # the overlay envelope of a link-column pair is the circle envelope
    q = scene.flat(scene.initial)
    gap = APFShield(scene)(q).gap
    col = np.flatnonzero(scene.pairs()[:, 1] == scene.n_links + 3)
    forced = np.full_like(gap, 10.0)
    forced[col[0]] = gap[col[0]]
    ov = nearest_overlay(scene, q, forced)
    a = scene.pairs()[col[0], 0]
    c = APFShield(scene).body_poses(APFShield(scene).kinematics(q))[0][a]
    env = ov.envelope
    np.testing.assert_allclose(np.linalg.norm(env - c, axis=1),
                               circle_safe_distance(c, APFShield(scene).body_poses(
                                   APFShield(scene).kinematics(q))[1][a], scene.body_sizes()[a], env, 0.15,
                                   eps=scene.eps), rtol=1e-12)


def test_paper_figure_draws_the_column_as_a_circle():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from apf_envs.paper import _draw_static

    fig, ax = plt.subplots()
    _draw_static(ax, column_scene())
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(circles) == 1 and circles[0].radius == 0.15 and tuple(circles[0].center) == COLUMN.center
    plt.close(fig)


# ----------------------------------------------------------------------------- env runs


def _column_exact(task, scene):
    """Exact distance of every link to the column (the audit's link-circle pairs), env 0."""
    pairs = scene.pairs()
    col = np.flatnonzero(pairs[:, 1] == scene.n_links + 3)
    return task._exact(task.sim.q[0], pairs[col])


def test_gym_env_with_a_column_stays_clear():
    import gymnasium as gym

    import apf_envs  # noqa: F401  (registers the envs)

    scene = column_scene()
    env = gym.make("apf_envs/PlanarArms-v0", scene=scene, task="random", shield="apf")
    task = env.unwrapped._task
    closest, steps = math.inf, 0
    for seed in range(3):
        env.reset(seed=seed)
        for t in range(80):
            high = env.action_space.high
            action = env.action_space.sample() if seed < 2 else high * (1.0 if (t // 20) % 2 == 0 else -1.0)
            _, _, term, trunc, info = env.step(action)
            assert np.all(task.sim.scene_gap[0] > 0.0)  # no guarded pair at D <= r (the apf terms are the pairs)
            exact = _column_exact(task, scene)
            assert np.all(exact > 0.0)
            closest = min(closest, float(exact.min()))
            steps += 1
            if term or trunc:
                break
    assert steps > 60 and math.isfinite(closest)


def test_parallel_env_with_a_column_random_and_full_push():
    from apf_envs.envs import PlanarArmsParallelEnv

    scene = column_scene()
    env = PlanarArmsParallelEnv(scene=scene, task="random", shield="apf")
    task = env._task
    closest = math.inf
    for mode in ("random", "push", "torque_push"):
        if mode == "torque_push":
            env = PlanarArmsParallelEnv(scene=scene, task="random", shield="apf", control="torque")
            task = env._task
        env.reset(seed=7)
        for t in range(100):
            if mode == "random":
                actions = {a: env.action_space(a).sample() for a in env.agents}
            else:  # every joint pushed to its limit, the sign flipping every 25 steps
                sign = 1.0 if (t // 25) % 2 == 0 else -1.0
                actions = {a: sign * env.action_space(a).high for a in env.agents}
            _, _, terms, truncs, infos = env.step(actions)
            assert np.all(task.sim.scene_gap[0] > 0.0)
            for info in infos.values():
                assert info["clearance"] > 0.0
            exact = _column_exact(task, scene)
            assert np.all(exact > 0.0)
            closest = min(closest, float(exact.min()))
            if not env.agents:
                break
    print(f"closest exact distance of a link to the column: {closest:.4f} m")
    assert closest < 0.25, closest  # measured: 0.107 m (full push)


def test_randomized_worlds_move_and_scale_the_column_per_env():
    """WorldRanges draws a circle as a circle (angle 0, one scale on its radius); per-env worlds
    carry its shape, and the report in each env's world equals numpy in that world."""
    from apf_envs.worlds import WorldRanges

    scene = column_scene()
    ranges = WorldRanges(obstacle_xy=(-0.2, 0.2), obstacle_angle=(-1.0, 1.0), obstacle_scale=(0.5, 1.5))
    rng = np.random.default_rng(16)
    worlds = [ranges.draw(scene, rng) for _ in range(4)]
    for w in worlds:
        col = w.obstacles[-1]
        assert col.shape == "circle" and col.angle == 0.0 and col.length == col.width != COLUMN.length
    # the sim's worlds: the wall must stay level for the initial configuration to be safe
    worlds = [WorldRanges(obstacle_xy=(-0.1, 0.1), obstacle_scale=(0.5, 1.5)).draw(scene, rng) for _ in range(4)]
    vec = VecSimulator(scene, "apf", num_envs=4)
    q = np.tile(scene.flat(scene.initial), (4, 1))
    for b, w in enumerate(worlds):
        vec.set_world(b, w)
    vec.reset(q)
    assert np.all(vec._world.obs[:, -1, 6] == 1.0)
    for b, w in enumerate(worlds):
        shield = APFShield(w)
        gap, r = shield.clearance(shield.kinematics(q[b]))
        oracle.assert_reported(vec.scene_gap[b], vec.scene_r[b], gap, r, w.rho)
        np.testing.assert_allclose(vec.exact_scene_clearance(b)[0], gap, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(vec._world.bound[b], kernel.world_of(w, vec._model, 1).bound[0])
