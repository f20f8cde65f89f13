"""Building the structures: ``pack`` (a ``Model`` of a scene and shield), ``world_of`` and
``set_world`` (the per-env ``World``).
"""

from __future__ import annotations

import math

import numpy as np

from .._bounds import safe_distance_bound
from ..scene import Scene
from .common import APF, Model, NO_SHIELD, OBS_COLUMNS, SPHERES, World


def pack(scene: Scene, shield, A, B, margin: float = 0.0) -> tuple[Model, int, int]:
    """The kernel's model of a scene under a shield: (``Model``, number of shield terms, number
    of scene pairs). shield: None or a shield of a compiled family (``shield.family``, and what
    the family needs from ``shield.kernel_data()``: ``apf_envs.shield``); A, B: (nq,) gains
    (zeros in torque mode); margin: the robust margin added to every shield term's r [m]."""
    f8 = np.float64
    nq = scene.nq
    arm_start = np.cumsum((0,) + scene.dofs).astype(np.int64)
    lengths = np.asarray([l for arm in scene.arms for l in arm.lengths], dtype=f8)
    pairs = scene.pairs().astype(np.int64)
    i2, e2, e1 = np.zeros((0, 2), np.int64), np.zeros(0, f8), np.zeros(0, np.int64)
    s_link, s_off, s_rad, lp, lp_start, lp_reach, ss, so = e1, e2, e2, i2, np.zeros(1, np.int64), e2, i2, i2
    family = getattr(shield, "family", None)
    data = shield.kernel_data() if family in ("apf", "spheres") else {}
    if family == "spheres":
        kind = SPHERES
        s_link = np.asarray(data["sphere_link"]).astype(np.int64)
        s_off = np.asarray(data["sphere_offset"]).astype(f8)
        s_rad = np.asarray(data["sphere_radius"]).astype(f8)
        # Link pairs in the order the sphere pairs are laid out (Scene.pairs order).
        link_pairs = [(a, b) for a, b in pairs if b < nq]
        counts = [int(np.sum(s_link == a) * np.sum(s_link == b)) for a, b in link_pairs]
        lp = np.asarray(link_pairs, dtype=np.int64).reshape(-1, 2)
        lp_start = np.cumsum([0] + counts).astype(np.int64)
        reach = [np.max(s_rad[s_link == l]) + np.max(np.abs(s_off[s_link == l])) for l in range(nq)]
        lp_reach = np.asarray([reach[a] + reach[b] for a, b in link_pairs], dtype=f8)
        ss = np.asarray(data["sphere_pairs"]).astype(np.int64).reshape(-1, 2)
        so = np.asarray(data["sphere_obstacle_pairs"]).astype(np.int64).reshape(-1, 2)
        n_gap = len(ss) + len(so)
    elif family == "apf":
        kind, n_gap = APF, len(pairs)
    elif shield is None:
        kind, n_gap = NO_SHIELD, 0
    else:
        raise ValueError(f"the compiled kernel knows the shield families 'apf' and 'spheres' and None, got "
                         f"{type(shield).__name__} (family {family!r})")
    # the avoidance range is the shield's own (its rho), the scene's without a shield
    q_lo, q_hi = scene.joint_limit_vectors()
    tau_lim = scene.torque_limit_vector()
    damping = float(data.get("damping", 0.0))
    if not (math.isfinite(damping) and damping >= 0.0):
        raise ValueError(f"{type(shield).__name__}.kernel_data()['damping'] must be a finite number >= 0 [N s/m], "
                         f"got {data['damping']!r}")
    if damping and kind != APF:
        raise ValueError(f"{type(shield).__name__}: the gap-rate damper ('damping' in kernel_data) is compiled for "
                         f"the 'apf' family only, not {family!r}")
    model = Model(arm_start=arm_start, lengths=lengths, A=np.asarray(A, f8), B=np.asarray(B, f8), pairs=pairs,
                  s_link=s_link, s_off=s_off, s_rad=s_rad, lp=lp, lp_start=lp_start, lp_reach=lp_reach, ss=ss, so=so,
                  kind=kind, rho=float(data.get("rho", scene.rho)), eps=float(scene.eps), delta=float(scene.delta),
                  limits=np.ascontiguousarray(np.stack([q_lo, q_hi, tau_lim]), dtype=f8),
                  rho_joint=float(scene.rho_joint), jointed=bool(np.isfinite(q_lo).any() or np.isfinite(q_hi).any()),
                  limited=bool(np.isfinite(tau_lim).any()), g0=float(scene.gravity), margin=float(margin),
                  damping=damping)
    return model, n_gap, len(pairs)


def _world_fields(scene: Scene, model: Model) -> dict:
    """One env's ``World`` fields (no leading axis) from a scene of the model's topology, by name
    (every field but ``gov``, the governor's: ``VecSimulator.govern``)."""
    f8 = np.float64
    codes = scene.body_shapes()[scene.n_links:]
    obs = np.asarray([(o.center[0], o.center[1], math.cos(o.angle), math.sin(o.angle), o.length, o.width, float(c),
                       o.speed_bound, 0.0) for o, c in zip(scene.obstacles, codes)], dtype=f8).reshape(-1, OBS_COLUMNS)
    sizes = scene.body_sizes().astype(f8)
    rad = scene.body_radii().astype(f8)
    masses = np.asarray([m for arm in scene.arms for m in arm.masses], dtype=f8)
    pairs = model.pairs
    a, b = pairs[:, 0], pairs[:, 1]
    # culling: the rounded bodies' bound (two rectangles: eq. (10)'s; a link against a circle, the circle envelope's)
    bound = np.asarray(safe_distance_bound(sizes[a], sizes[b], eps=model.eps, delta=model.delta, radius_a=rad[a],
                                           radius_b=rad[b]), dtype=f8).reshape(len(pairs))
    core = np.maximum(sizes - 2.0 * rad[:, None], 0.0)
    half_extent = 0.5 * np.hypot(core[:, 0], core[:, 1]) + rad  # kernel.geometry._half_extent
    so_reach = (model.s_rad[model.so[:, 0]] + half_extent[scene.n_links + model.so[:, 1]]).astype(f8)
    nq = len(masses)  # the plant is the controller's model, nothing disturbs it (VecSimulator.set_plant, disturb)
    com = np.full(nq, 0.5)
    return dict(bases=np.asarray([arm.base for arm in scene.arms], dtype=f8).reshape(-1, 2), obs=obs, sizes=sizes,
                rad=rad, masses=masses, inertias=np.asarray([i for arm in scene.arms for i in arm.inertias], dtype=f8),
                bound=bound, so_reach=so_reach, com=com, nominal=np.stack([masses, com]), friction=np.zeros((2, nq)),
                ext=np.zeros(nq), est=np.zeros(nq))


def world_of(scene: Scene, model: Model, num_envs: int) -> World:
    """The ``World`` of N envs that all hold ``scene``'s world, ungoverned (``World.gov`` (N, 0):
    ``VecSimulator.govern`` sets it)."""
    fields = {k: np.broadcast_to(f, (num_envs,) + f.shape).copy() for k, f in _world_fields(scene, model).items()}
    return World(**fields, gov=np.zeros((num_envs, 0)))


def set_world(world: World, b: int, scene: Scene, model: Model) -> None:
    """Rewrite env b's rows of ``world`` from ``scene`` (same arms' joint counts and lengths,
    same obstacle count: what ``model`` was packed from; the caller checks). ``World.gov`` is
    left as it is (the governor's constants: ``VecSimulator.govern``)."""
    for name, value in _world_fields(scene, model).items():
        getattr(world, name)[b] = value
