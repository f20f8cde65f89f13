"""The compiled kernel against the plain numpy implementation, culling, and the batched
simulator against one-state simulators."""

import math

import numpy as np
import pytest

from apf_envs import Arm, Obstacle, Scene, kernel, paper_scene
from apf_envs.integrate import Simulator, UnsafeStepError, VecSimulator
from apf_envs.shield import APFShield
from tests.oracle import shield as oracle


def mixed_scene():
    """Three arms of 2, 4 and 3 links (different sizes and masses), a floor and a tilted wall."""
    arms = (
        Arm(base=(-1.2, 0.1), lengths=(0.8, 0.6), widths=(0.12, 0.08), masses=(1.5, 0.7), mount=0),
        Arm(base=(0.0, 0.1), lengths=(0.5, 0.4, 0.4, 0.3), widths=(0.1, 0.1, 0.08, 0.06),
            masses=(1.0, 0.8, 0.6, 0.4), mount=0),
        Arm(base=(1.1, 0.1), lengths=(0.7, 0.5, 0.35), widths=(0.14, 0.1, 0.07), masses=(1.8, 1.0, 0.5), mount=0),
    )
    obstacles = (Obstacle(center=(0.0, 0.0), angle=0.0, length=4.0, width=0.1),
                 Obstacle(center=(0.4, 1.6), angle=0.5, length=0.8, width=0.1))
    return Scene(arms=arms, obstacles=obstacles, stiffness=((5, 3), (6, 4, 3, 2), (7, 4, 2)),
                 damping=((6, 5), (8, 7, 6, 5), (8, 6, 4)), name="mixed")


def circle_scene():
    """The mixed scene with a round column (a circular obstacle) in the arms' reach."""
    base = mixed_scene()
    column = Obstacle.circle((0.55, 0.75), 0.12, name="column")
    return Scene(arms=base.arms, obstacles=base.obstacles + (column,), stiffness=base.stiffness,
                 damping=base.damping, name="mixed_circle")


SCENES = {"paper": paper_scene, "mixed": mixed_scene, "circle": circle_scene}


def random_states(scene, shield, n, rng, margin=0.02):
    """n states with every guarded term at D - r >= margin (the states an integrator accepts,
    away from round-off amplification at the barrier), some of them inside the avoidance range."""
    out = []
    while len(out) < n:
        q = rng.uniform(-math.pi, math.pi, size=(256, scene.nq))
        if scene.initial is not None:
            q[:128] = scene.flat(scene.initial) + 0.4 * rng.standard_normal((128, scene.nq))
        gap = shield(q).gap
        out.extend(q[np.all(gap >= margin, axis=-1)])
    q = np.asarray(out[:n])
    dq = 2.0 * rng.standard_normal((n, scene.nq))
    return np.concatenate((q, dq, np.zeros((n, 1))), axis=1)


def kernel_eval(vec, Y, act, cull, hdamp=0.0):
    N, nq = Y.shape[0], vec.scene.nq
    g = max(vec.n_terms, 1)
    buf = np.zeros((N, kernel.scratch_size(nq, vec._max_dof, vec.n_terms)))
    out = dict(DDQ=np.zeros((N, nq)), TAU=np.zeros((N, nq)), GAP=np.zeros((N, g)), RR=np.zeros((N, g)),
               OUT=np.zeros((N, 6)))
    world = kernel.world_of(vec.scene, vec._model, N)  # every state in the scene's own world
    cfg = vec._cfg._replace(cull=cull, hdamp=hdamp)
    kernel.eval_batch(vec._model, world, cfg, Y, act, buf, kernel.EvalOut(**out))
    return out


def numpy_rhs(ref, y, act):
    """``ref.rhs(y, act)`` (a reference ``Simulator``) with the shield's terms from the numpy
    oracle (``tests/oracle/shield.py``; ``shield.evaluate`` runs the kernel)."""
    nq = ref.scene.nq
    terms = ref.terms(y[:nq], y[nq: 2 * nq])
    if terms.shield is not None:
        terms = terms._replace(shield=oracle.evaluate(ref.shield, oracle.kinematics(ref.scene, y[:nq])))
    return ref._deriv(y, act, terms), terms


def rel(a, b):
    """Norm-wise relative difference (the barrier makes single entries of tau ~1e5 N m)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


@pytest.mark.parametrize("scene_name", list(SCENES))
@pytest.mark.parametrize("shield_name", ["apf", "spheres", None])
@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_kernel_equals_numpy_reference(scene_name, shield_name, control):
    scene = SCENES[scene_name]()
    rng = np.random.default_rng(1)
    vec = VecSimulator(scene, shield_name, control=control)
    ref = Simulator(scene, shield_name, control=control, integrator="reference")
    Y = random_states(scene, APFShield(scene) if shield_name is None else vec.shield, 60, rng)
    act = (Y[:, : scene.nq] + 0.5 * rng.standard_normal((60, scene.nq)) if control == "impedance"
           else 20 * rng.standard_normal((60, scene.nq)))
    active = 0
    for hdamp in (0.0, 0.01):
        for cull in (False, True):
            out = kernel_eval(vec, Y, act, cull, hdamp)
            for b in range(len(Y)):
                d, terms = numpy_rhs(ref, Y[b], act[b])
                nq = scene.nq
                ddq_ref = d[nq: 2 * nq]
                if hdamp:
                    # (M + h B) ddq = M ddq_explicit, block by block (B diagonal)
                    ddq_ref = np.concatenate([np.linalg.solve(M + hdamp * np.diag(ref.B[s]), M @ ddq_ref[s])
                                              for M, s in zip(terms.M, scene.arm_slices)])
                assert rel(out["DDQ"][b], ddq_ref) < 1e-12
                assert rel(out["OUT"][b, 0], ref._lyapunov(Y[b], act[b], terms)) < 1e-12
                assert rel(out["OUT"][b, 1], d[-1]) < 1e-12
                if terms.shield is None:
                    assert out["OUT"][b, 4] == 0.0 and not out["TAU"][b].any()
                    continue
                assert rel(out["TAU"][b], terms.shield.torque) < 1e-12
                assert rel(out["OUT"][b, 4], terms.shield.potential) < 1e-12
                assert out["OUT"][b, 5] == terms.shield.active
                active += int(terms.shield.active)
                evaluated = ~np.isnan(out["GAP"][b, : vec.n_terms])
                if not cull:
                    assert evaluated.all()
                np.testing.assert_allclose(out["GAP"][b, : vec.n_terms][evaluated], terms.shield.gap[evaluated],
                                           rtol=0, atol=1e-12)
                np.testing.assert_allclose(out["RR"][b, : vec.n_terms][evaluated], terms.shield.r[evaluated],
                                           rtol=0, atol=1e-12)
                # a culled term is one whose potential is provably 0: D - r >= rho
                assert np.all(terms.shield.gap[~evaluated] >= scene.rho)
    if shield_name is not None:
        assert active > 0, "some states must have shield terms inside their range"


@pytest.mark.parametrize("shield_name", ["apf", "spheres"])
def test_culling_changes_no_torque(shield_name):
    scene = mixed_scene()
    rng = np.random.default_rng(2)
    vec = VecSimulator(scene, shield_name)
    Y = random_states(scene, vec.shield, 200, rng)
    act = Y[:, : scene.nq].copy()
    full, culled = kernel_eval(vec, Y, act, False), kernel_eval(vec, Y, act, True)
    for key in ("DDQ", "TAU"):
        np.testing.assert_array_equal(full[key], culled[key])
    np.testing.assert_array_equal(full["OUT"][:, [0, 1, 3, 4, 5]], culled["OUT"][:, [0, 1, 3, 4, 5]])
    n_culled = int(np.isnan(culled["GAP"][:, : vec.n_terms]).sum())
    assert n_culled > 0.3 * Y.shape[0] * vec.n_terms, "the test scene must cull a good share of its terms"
    # whole trajectories, too: culling on and off step to identical states
    runs = []
    for culling in (True, False):
        v = VecSimulator(scene, shield_name, num_envs=len(Y[:20]))
        v.culling = culling
        v.reset(Y[:20, : scene.nq])
        for _ in range(30):
            v.step(act[:20])
        runs.append((v.q, v.dq, v.gap.copy(), v.r.copy()))
    (q1, dq1, gap1, r1), (q0, dq0, gap0, r0) = runs
    np.testing.assert_array_equal(q1, q0)
    np.testing.assert_array_equal(dq1, dq0)
    # the same gaps, except that the culled run reports a far term's proven bound (r NaN)
    assert (shield_name == "apf") == np.isnan(r1).any()
    oracle.assert_reported(gap1, r1, gap0, r0, scene.rho, atol=0.0)


def test_safe_distance_bound_covers_every_culled_pair():
    """The culling radius is a proven bound on r: check it on random poses of every scene pair."""
    scene = mixed_scene()
    shield = APFShield(scene)
    rng = np.random.default_rng(3)
    q = rng.uniform(-math.pi, math.pi, size=(20000, scene.nq))
    r = shield.clearance(shield.kinematics(q))[1]
    vec = VecSimulator(scene, "apf")
    bound = vec._world.bound[0]
    assert np.all(r <= bound)


@pytest.mark.parametrize("scheme", ["implicit", "rk4"])
@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_vector_simulator_equals_single_simulators(scheme, control):
    """N envs stepped together (serially and over threads) give the trajectories of N
    one-state simulators, bit for bit."""
    scene = paper_scene()
    rng = np.random.default_rng(4)
    N = kernel.PARALLEL_MIN_BATCH + 3  # large enough for the threaded path
    q0 = scene.flat(scene.initial) + 0.05 * rng.standard_normal((N, scene.nq))
    vec = VecSimulator(scene, "apf", control=control, num_envs=N, scheme=scheme)
    vec.reset(q0)
    singles = [Simulator(scene, "apf", control=control, integrator=scheme) for _ in range(N)]
    for s, q in zip(singles, q0):
        s.reset(q)
    base = scene.flat(scene.goals) if control == "impedance" else np.zeros(scene.nq)
    for k in range(40):
        act = base + (0.3 if control == "impedance" else 15.0) * rng.standard_normal((N, scene.nq))
        mask = np.ones(N, dtype=bool)
        mask[k % N] = False  # one env sits out each step
        info = vec.step(act, mask)
        for b, s in enumerate(singles):
            if mask[b]:
                one = s.step(act[b])
                assert info.steps[b] == one.steps and info.rejected[b] == one.rejected
                np.testing.assert_array_equal(info.peak_shield_torque[b], one.peak_shield_torque)
            np.testing.assert_array_equal(vec.q[b], s.q)
            np.testing.assert_array_equal(vec.dq[b], s.dq)


def test_stepping_leaves_no_numba_memory_behind(monkeypatch):
    """The kernel's functions borrow their arrays (``kernel._jit(borrow=True)``: no reference
    counting) inside loops that count references: every numba allocation a step, an audit, an
    observation or a reset makes (the arrays it wraps, the scratch it allocates) is freed by
    the time it returns, over the serial loops (one env) and the threaded ones (32). The jitted
    loops: the module compiled ahead of time (``kernel.aot``, the same functions) counts its
    allocations in its own runtime, which numba's statistics do not see."""
    import gc

    import gymnasium as gym
    from numba.core.runtime import _nrt_python, rtsys

    import apf_envs  # noqa: F401  (registers the gym ids)
    from apf_envs.kernel import bound

    monkeypatch.setattr(bound, "_AOT", None)  # the jitted loops
    envs = [gym.make("apf_envs/PlanarArms-v0", task="random"),
            gym.make_vec("apf_envs/PlanarArms-v0", num_envs=32, vectorization_mode="vector_entry_point",
                         task="random")]
    for env in envs:  # compile, and reach the steady state, outside the count
        env.reset(seed=0)
        env.step(env.action_space.sample())

    def alive():
        gc.collect()
        stats = rtsys.get_allocation_stats()
        return stats.mi_alloc - stats.mi_free, stats.mi_alloc

    was = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    try:
        before = alive()
        for env in envs:
            for _ in range(20):
                env.step(env.action_space.sample())
            env.reset(seed=1)
        after = alive()
    finally:
        if not was:
            _nrt_python.memsys_disable_stats()
    assert after[1] > before[1] + 1000  # the count ran: numba allocated on these calls
    assert after[0] == before[0]  # and freed all of it


def test_vector_reset_refuses_a_joint_past_its_limit_and_changes_nothing():
    scene = paper_scene()  # the presets' joint limits: joint 0 in (0.28 pi, 0.72 pi)
    vec = VecSimulator(scene, "apf", num_envs=2)
    q = np.tile(scene.flat(scene.initial), (2, 1))
    vec.reset(q)
    bad = q.copy()
    bad[1, 0] = 0.2
    with pytest.raises(ValueError, match=r"env 1: initial configuration is outside the joint limits: joint 0 at 0.2"):
        vec.reset(bad)
    np.testing.assert_array_equal(vec.q, q)


def test_vector_reset_refuses_an_unsafe_env_and_changes_nothing():
    scene = paper_scene(joint_limits=False)  # free joints: the arm can be put across the other's base
    vec = VecSimulator(scene, "apf", num_envs=3)
    q = np.tile(scene.flat(scene.initial), (3, 1))
    vec.reset(q)
    before = vec.q
    bad = q.copy()
    bad[1, 0:4] = [0.2, 0.0, 0.0, 0.0]  # arm 0 straight out, up across the middle: into arm 1's base link
    with pytest.raises(ValueError, match=r"env 1: initial configuration is unsafe: pair arm_0\.link_\d / arm_1.* "
                                         r"D - r = -"):
        vec.reset(bad)
    np.testing.assert_array_equal(vec.q, before)
    with pytest.raises(ValueError, match=r"must have shape \(3, 8\)"):
        vec.reset(np.zeros((2, 8)))
    with pytest.raises(ValueError, match="mask must be a bool array of shape"):
        vec.step(np.zeros((3, 8)), mask=[1, 0, 1])
    with pytest.raises(ValueError, match="finite"):
        vec.step(np.full((3, 8), np.nan))


def test_vector_step_that_cannot_be_made_safe_advances_no_env():
    scene = paper_scene()
    vec = VecSimulator(scene, "apf", control="torque", ctrl_dt=0.02, sim_dt=0.02, num_envs=2, max_halvings=0)
    vec.reset(scene.flat(scene.initial))
    ram = np.zeros((2, scene.nq))
    ram[:, 0], ram[:, 4] = -100.0, 100.0
    ram[0] = 0.0  # env 0 is harmless; env 1 rams until a step fails
    with pytest.raises(UnsafeStepError, match="env 1: .*the state was not advanced"):
        for _ in range(200):
            before = vec.q, vec.dq, vec.gap.copy()
            vec.step(ram)
    for now, then in zip((vec.q, vec.dq, vec.gap), before):
        np.testing.assert_array_equal(now, then)
    assert vec.gap.min() > 0


def test_exact_distance_kernel_equals_numpy_geometry():
    """The compiled exact audit (``kernel.rect_distance``, which ``safety.pair_distance`` runs)
    against the numpy oracle (tests/oracle/safety.py, checked against shapely), overlaps,
    obstacles and trimmed mount pairs included."""
    from apf_envs.safety import pair_distance
    from tests.oracle import safety as oracle

    scene = mixed_scene()
    shield = APFShield(scene)
    rng = np.random.default_rng(6)
    q = rng.uniform(-math.pi, math.pi, size=(3000, scene.nq))
    C, ANG = shield.body_poses(shield.kinematics(q))
    pairs, trim = scene.audit_pairs()
    ref = oracle.pair_distance(C, ANG, scene.body_sizes(), pairs, trim)
    out = pair_distance(C, ANG, scene.body_sizes(), pairs, trim)
    assert (ref < 0).mean() > 0.02 and (ref > 0).mean() > 0.5
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shield_name", ["apf", "spheres", None])
def test_arm_report_equals_numpy(shield_name):
    """Per-arm clearance, closest term, exact clearance, certified floor and its check, from
    the compiled audit, against numpy over the same terms."""
    from apf_envs.safety import certified_floor, pair_distance

    scene = mixed_scene()
    rng = np.random.default_rng(7)
    N = 40
    vec = VecSimulator(scene, shield_name, num_envs=N)
    audit = APFShield(scene)
    Y = random_states(scene, audit if shield_name is None else vec.shield, N, rng)
    vec.reset(Y[:, : scene.nq], Y[:, scene.nq: 2 * scene.nq])
    goal = Y[:, : scene.nq] + 0.1
    V_bar = rng.uniform(0, 50, N)
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    terms = vec.shield.pair_bodies if vec.shield is not None else scene.pairs()
    gap, r = (vec.gap, vec.r) if vec.shield is not None else (vec.scene_gap, vec.scene_r)
    out = np.zeros((N, 3, len(kernel.REPORT_COLUMNS)))
    idx = np.zeros((N, 3), dtype=np.int64)
    audit_spec = kernel.audit_of(scene, terms, exact_on=True, shielded=vec.shield is not None)
    kernel.arm_report(np.ones(N, dtype=bool), vec._model, vec._world, audit_spec,
                      kernel.AuditData(vec._y, goal, gap, r, vec.shield_torque, V_bar, out, idx))
    # the exact audit covers every pair that can meet: the guarded ones, then each first link
    # with its mount, its joint housing trimmed (Scene.audit_pairs)
    audit_pairs, trim = scene.audit_pairs()
    assert len(audit_pairs) == len(scene.pairs()) + 3 and np.all(trim[-3:] > 0)
    exact = pair_distance(*audit.body_poses(audit.kinematics(Y[:, : scene.nq])), scene.body_sizes(), audit_pairs,
                          trim)
    far = np.isnan(r)  # a far term reports its bound (kernel._fill_report): V = 0, gap >= rho, floor rho
    assert far.any() == (shield_name != "spheres") and np.all(gap[far] >= scene.rho)  # sphere terms: exact
    floor = np.where(far, scene.rho, certified_floor(np.where(far, 0.0, r), scene.rho, V_bar[:, None]))
    for i, s in enumerate(scene.arm_slices):
        mine = (owner[terms] == i).any(axis=1)
        mine_pairs = (owner[audit_pairs] == i).any(axis=1)
        np.testing.assert_allclose(out[:, i, 0], np.linalg.norm(Y[:, s] - goal[:, s], axis=1), rtol=1e-14)
        np.testing.assert_array_equal(out[:, i, 2], gap[:, mine].min(axis=1))
        np.testing.assert_array_equal(idx[:, i], np.flatnonzero(mine)[np.argmin(gap[:, mine], axis=1)])
        np.testing.assert_allclose(out[:, i, 3], exact[:, mine_pairs].min(axis=1), rtol=0, atol=1e-12)
        mount = np.flatnonzero(mine_pairs[len(scene.pairs()):]) + len(scene.pairs())  # its first link's mount
        np.testing.assert_allclose(out[:, i, kernel.MOUNT], exact[:, mount].min(axis=1), rtol=0, atol=1e-12)
        if vec.shield is not None:
            np.testing.assert_allclose(out[:, i, 4], floor[:, mine].min(axis=1), rtol=1e-12)
            np.testing.assert_array_equal(out[:, i, 5] > 0.5, np.all((gap >= floor)[:, mine], axis=1))
            np.testing.assert_allclose(out[:, i, 6], np.linalg.norm(vec.shield_torque[:, s], axis=1), rtol=1e-14)


@pytest.mark.parametrize("shield_name", ["apf", "spheres", None])
def test_report_arrays_equal_numpy(shield_name):
    """What VecSimulator reports after a reset and after steps (every term's gap and r, the
    scene pairs' eq. (10) gap and r, tau_avoid, W, KE) equals the numpy implementation at
    the same states; a far pair reports its proven bound (r NaN, gap in [rho, exact]), and
    ``exact_scene_clearance`` gives every pair exactly."""
    scene = mixed_scene()
    rng = np.random.default_rng(8)
    N = 12
    vec = VecSimulator(scene, shield_name, num_envs=N)
    audit = APFShield(scene)
    Y = random_states(scene, audit if shield_name is None else vec.shield, N, rng)
    vec.reset(Y[:, : scene.nq])
    for k in range(3):
        if k:
            vec.step(Y[:, : scene.nq] + 0.2)
        ref = Simulator(scene, shield_name, integrator="reference")
        for b in range(N):
            terms = ref.terms(vec.q[b], vec.dq[b])
            if terms.shield is not None:
                terms = terms._replace(shield=oracle.evaluate(ref.shield, oracle.kinematics(scene, vec.q[b])))
            gap, r = audit.clearance(terms.kins)
            oracle.assert_reported(vec.scene_gap[b], vec.scene_r[b], gap, r, scene.rho)
            exact = vec.exact_scene_clearance(b)  # every pair exactly, on request
            np.testing.assert_allclose(exact[0], gap, rtol=0, atol=1e-12)
            np.testing.assert_allclose(exact[1], r, rtol=0, atol=1e-12)
            ke = sum(0.5 * vec.dq[b][s] @ M @ vec.dq[b][s] for M, s in zip(terms.M, scene.arm_slices))
            assert rel(vec.kinetic[b], ke) < 1e-12
            if terms.shield is not None:
                oracle.assert_reported(vec.gap[b], vec.r[b], terms.shield.gap, terms.shield.r, scene.rho)
                assert rel(vec.shield_torque[b], terms.shield.torque) < 1e-12
                assert rel(vec.potential[b], terms.shield.potential) < 1e-12


def test_the_envs_fault_brake_never_raises_where_raise_does():
    """The period of ``test_vector_step_that_cannot_be_made_safe_advances_no_env`` with
    ``fault="brake"`` (the envs'): no exception, the failing env braked on damping alone and marked
    unguarded, the harmless one stepped as with ``fault="raise"``."""
    scene = paper_scene()
    ram = np.zeros((2, scene.nq))
    ram[:, 0], ram[:, 4] = -100.0, 100.0
    ram[0] = 0.0
    sims = [VecSimulator(scene, "apf", control="torque", ctrl_dt=0.02, sim_dt=0.02, num_envs=2, max_halvings=0,
                         fault=f) for f in ("raise", "brake")]
    for v in sims:
        v.reset(scene.flat(scene.initial))
    unguarded = 0
    for _ in range(200):
        try:
            sims[0].step(ram)
        except UnsafeStepError:
            break
        info = sims[1].step(ram)
        np.testing.assert_array_equal(sims[0].q, sims[1].q)
    else:
        raise AssertionError("the raising simulator must meet a period it cannot make safe")
    for _ in range(20):
        info = sims[1].step(ram)
        unguarded += int(info.unguarded[1])
        assert not info.unguarded[0] and np.all(np.isfinite(sims[1].q))
    assert unguarded > 0
    with pytest.raises(ValueError, match="fault must be one of"):
        VecSimulator(scene, "apf", fault="ignore")


@pytest.mark.parametrize("nq,max_dof,n_gap", [(1, 1, 0), (6, 3, 27), (48, 6, 1224)])
def test_carve_tiles_the_scratch_row(nq, max_dof, n_gap):
    """``_carve``'s views cover the row after the header exactly once each, and end where
    ``scratch_size`` says: a field added to ``Work`` without its length, or a length changed in one
    place only, fails here."""
    size = kernel.scratch_size(nq, max_dof, n_gap)
    buf = np.zeros(size)
    work = kernel._carve.py_func(buf, nq, max_dof, n_gap)
    views = [work.head, *work.kin] + [f for f in work[2:]]
    assert len(views) == len(kernel.Work._fields) - 1 + len(kernel.Kin._fields)
    for v in views:
        assert np.shares_memory(v, buf) and v.size > 0
        v += 1.0
    np.testing.assert_array_equal(buf, 1.0)  # every entry in exactly one view
    assert sum(v.size for v in views) == size
