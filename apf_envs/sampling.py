"""Admissible configurations drawn arm by arm, for scenes where a uniform draw of every joint at
once is almost never admissible.

The random task draws its start and goal uniformly in the joint box and keeps a draw only if it
is admissible (``ArmsCore._admissible``: every guarded pair at ``D - r >= start_margin``, no
first link in its mount). The chance that all arms are clear at once falls geometrically with
the number of arms: 2 % of uniform draws on the paper preset (2 arms of 4 links), none in
20,000 on ``arms8x6`` (8 arms of 6 links 1 m apart, measured), whose arms each fold into
themselves or the floor most of the time. ``armwise`` instead places the arms one after
another, arm ``i`` drawn uniformly in its own joint box and kept only if its own pairs are
clear: its links with each other, with the obstacles, with its mount and with the arms already
placed (those pairs alone, eq. (10)'s ``D - r`` and the mount's exact distance, as
``_admissible``). An arm that cannot be placed in ``ARM_TRIES`` batches starts the
configuration over from arm 0, and the whole configuration is checked by ``_admissible``
(which also holds a shield's own terms, the sphere cover's) before it is kept.

The draws are those of a sequential rejection sampler, not of the uniform law restricted to
the admissible set (the arms placed first are a little freer); every kept configuration is
admissible. ``ArmsCore.sample_admissible`` uses it for scenes of more than ``UNIFORM_MAX_ARMS`` arms
with a uniform draw (the random task, not the crossing task's draws about a goal); scenes
of fewer arms draw exactly as before.
"""

from __future__ import annotations

import numpy as np

from .dynamics import forward_kinematics
from .safe_distance import safe_distance
from .safety import pair_distance

__all__ = ["ARM_TRIES", "BATCH", "RESTARTS", "UNIFORM_MAX_ARMS", "ArmwisePlan", "NoAdmissibleStart", "armwise"]

UNIFORM_MAX_ARMS = 2  # scenes of up to this many arms draw every joint at once (the paper preset)
BATCH = 64  # draws of one arm checked together
ARM_TRIES = 8  # batches for one arm before the configuration starts over
RESTARTS = 64  # configurations started over before giving up


class NoAdmissibleStart(RuntimeError):
    """No admissible configuration was found for some envs (``envs``: their indices) in the
    sampling budget: the ``RuntimeError`` an env's reset raises for a scene (or a drawn world)
    too crowded for its start and goal."""

    def __init__(self, message: str, envs=()):
        super().__init__(message)
        self.envs = tuple(envs)


class ArmwisePlan:
    """The pairs each placement stage checks, for one world (a ``Scene``) and its audit.

    Stage i: the scene pairs whose later body is arm i's (``max`` of the owners, obstacles
    -1): arm i's links with each other, with every obstacle but its mount, and with the arms
    before it; and arm i's first link with its mount (exact, joint housing trimmed)."""

    def __init__(self, world, mounts, trim):
        """world: the ``Scene``; mounts (k, 2), trim (k,): the mount pairs and their trims
        (``Scene.audit_pairs``' last rows, ``ArmsCore._mount_pairs``, ``_mount_trim``)."""
        self.world = world
        n_links = world.n_links
        owner = np.concatenate([world.link_owner(), np.full(len(world.obstacles), -1)])
        pairs = world.pairs()
        last = np.maximum(owner[pairs[:, 0]], owner[pairs[:, 1]])
        sizes, radii = world.body_sizes(), world.body_radii()
        self.sizes, self.radii = sizes, radii
        self.stages = []
        mounts, trim = np.asarray(mounts, dtype=np.intp).reshape(-1, 2), np.asarray(trim, dtype=float)
        for i in range(len(world.arms)):
            sel = pairs[last == i]
            a, b = sel[:, 0], sel[:, 1]
            m = owner[mounts[:, 0]] == i if len(mounts) else np.zeros(0, dtype=bool)
            self.stages.append((a, b, sizes[a], sizes[b], radii[a], radii[b], mounts[m], trim[m]))
        self.obs_centers = np.asarray([o.center for o in world.obstacles], dtype=float).reshape(-1, 2)
        self.obs_angles = np.asarray([o.angle for o in world.obstacles], dtype=float)
        self.n_links = n_links

    def clear(self, i: int, centers, angles, margin: float) -> np.ndarray:
        """(batch,) whether stage i's pairs are clear at body poses centers (batch, n_bodies, 2),
        angles (batch, n_bodies): eq. (10)'s ``D - r >= margin``, and the mount pair's exact
        distance > 0."""
        a, b, size_a, size_b, rad_a, rad_b, mounts, trim = self.stages[i]
        w = self.world
        pa, pb = centers[:, a], centers[:, b]
        r = safe_distance(pa, angles[:, a], size_a, pb, angles[:, b], size_b, eps=w.eps, delta=w.delta,
                          radius_a=rad_a, radius_b=rad_b)
        ok = np.all(np.linalg.norm(pb - pa, axis=-1) - r >= margin, axis=-1)
        if len(mounts):
            ok &= np.all(pair_distance(centers, angles, self.sizes, mounts, trim, radii=self.radii) > 0, axis=-1)
        return ok


def armwise(core, rng, low, high, env: int = 0, plan: ArmwisePlan | None = None) -> tuple[np.ndarray | None, int]:
    """One admissible configuration (nq,) of env ``env``'s world, drawn arm by arm from ``rng``
    uniformly in [low, high] (each (nq,), already cut to the joint limits), and the number of
    single-arm draws it took; (None, draws) if ``RESTARTS`` configurations all failed.
    ``core``: the ``ArmsCore`` (its ``_admissible`` and margins)."""
    world = core.sim.scenes[env]
    if plan is None:
        plan = ArmwisePlan(world, core._mount_pairs, core._mount_trim)
    shield = core._audits[env][1]
    margin = core.config.start_margin + (core.config.shield_margin if shield is not None else 0.0)
    n_bodies = world.n_bodies
    slices = world.arm_slices
    draws = 0
    for _ in range(RESTARTS):
        q = np.zeros(world.nq)
        centers, angles = np.zeros((n_bodies, 2)), np.zeros(n_bodies)
        centers[plan.n_links:], angles[plan.n_links:] = plan.obs_centers, plan.obs_angles
        for i, (arm, sl) in enumerate(zip(world.arms, slices)):
            links = slice(sl.start, sl.stop)  # a link's body index is its joint index
            for _ in range(ARM_TRIES):
                qi = rng.uniform(low[sl], high[sl], size=(BATCH, arm.dof))
                draws += BATCH
                kin = forward_kinematics(arm, qi)
                C = np.broadcast_to(centers, (BATCH, n_bodies, 2)).copy()
                A = np.broadcast_to(angles, (BATCH, n_bodies)).copy()
                C[:, links], A[:, links] = kin.centers, kin.angles
                good = np.flatnonzero(plan.clear(i, C, A, margin))
                if len(good):
                    k = good[0]
                    q[sl], centers[links], angles[links] = qi[k], kin.centers[k], kin.angles[k]
                    break
            else:
                break  # arm i found no place: start over
        else:
            if core._admissible(q[None], env)[0]:
                return q, draws
    return None, draws
