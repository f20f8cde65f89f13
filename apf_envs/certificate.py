"""The per-step certificate: three states, and the premises behind them.

Every step of every env API reports, per arm,

- ``info["certificate"]`` (int): ``CERTIFIED`` (2), every premise of the theorem the
  configuration runs under was checked at this step and holds; ``VOID`` (0), that theorem
  applies but a premise failed; ``NONE`` (1), the configuration proves nothing (no shield, a
  shield that certifies nothing such as the CBF-QP filter). ``CODES[code]`` is its name.
  An env-level value (the Gymnasium envs) is the minimum over arms: void before none before
  certified.
- ``info["certificate_premises"]`` (int): the failed premises as a bit mask over ``PREMISES``
  (0: none failed). ``premise_names(mask)`` spells it out. An env-level value ORs the arms'.
- ``info["certificate_holds"]`` (bool): ``certificate == CERTIFIED``.

The theorems (``docs/limits.md``, "The certificate"):

- ``"energy"`` (the potential-field shields, DESIGN.md 3): while the motors deliver every torque
  the shield asks for, the model and the state the shield sees are the plant's, and the
  disturbance stays within its declared bound, ``L <= V_bar`` over every period, so every
  guarded term stays at or above its certified floor and no guarded pair touches. The joint
  limits of a scene enter ``W`` like pairs, so a first link whose joint range keeps it off its
  mount (``mount_guard``) is guarded too.
- ``"braking"`` (``governor="braking"``, ``apf_envs.braking``): a state in the safe set ``S``
  from which the brake, within the torque limits, stops every arm in the free space; the blend
  of the brake into the policy's law keeps the continuous-time plant in ``S``.

The premises (bits of ``certificate_premises``):

- ``IN_SET``: the state is in the theorem's set (``"energy"``: every term at or above its
  floor; ``"braking"``: ``braking_margin`` and ``joint_braking_margin`` >= 0 at the period's
  simulated end; the blend's theorem, ``apf_envs.braking``, keeps the continuous plant in S).
- ``TORQUE``: no torque the theorem needs was clipped by a motor limit (``"energy"``: no
  joint saturated in the period; ``"braking"``: the brake, alone or blended in, never asked
  for more than a limit).
- ``DISTURBANCE``: the period's disturbance kept to its declared bound (``"braking"``: no
  disturbance, which its theorem does not model).
- ``MODEL``: the controller's model and the state its shield sees are the plant's (no
  ``mismatch``, no estimation noise).
- ``GUARDED``: every pair of bodies that can touch is guarded: each mounted first link is held
  off its mount by its joint limits (``mount_guard``). A scene property, fixed at construction.
- ``PERIOD``: the period ran under its guard (not ``unguarded``: the brake could not keep the
  env safe either, or it was already in contact). ``"energy"`` only: the braking governor's blend
  keeps the continuous-time plant in S whatever the integrator's rejection rules, so an unguarded
  governed period (a state inside an APF envelope after a braked one) is certified on the other
  premises.
- ``AUDIT``: the exact audit finds every pair apart and every joint inside its limits. A
  theorem whose other premises hold implies it; the bit is the run-time check of that
  implication, and the audit benchmark (``benchmarks/certificate_audit.py``) counts how often
  it alone voided a certificate (it must be never). With moving bodies (``apf_envs.moving``) the
  braking theorem's conclusion is that no arm touches a body while the arms move: a body that walks
  into arms at rest (``passive_contact``) is reported as a contact but does not set this bit.
- ``BODIES``: every moving body kept within its declared speed bound over the period (the braking
  theorem charges its travel at that bound, ``apf_envs.braking``, "Moving bodies"). The ``"energy"``
  theorem assumes static bodies: the envs refuse a moving body without the governor.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CERTIFIED", "CODES", "NONE", "PREMISES", "VOID", "certificate_codes", "mount_guard",
           "premise_names"]

VOID, NONE, CERTIFIED = 0, 1, 2
CODES = ("void", "none", "certified")

IN_SET, TORQUE, DISTURBANCE, MODEL, GUARDED, PERIOD, AUDIT, BODIES = (1 << k for k in range(8))
PREMISES = {"in_set": IN_SET, "torque": TORQUE, "disturbance": DISTURBANCE, "model": MODEL, "guarded": GUARDED,
            "period": PERIOD, "audit": AUDIT, "bodies": BODIES}


def premise_names(mask: int) -> tuple[str, ...]:
    """The names of the premises set in ``mask`` (an int of ``certificate_premises``)."""
    mask = int(mask)
    return tuple(name for name, bit in PREMISES.items() if mask & bit)


def certificate_codes(applies: bool, failed: np.ndarray) -> np.ndarray:
    """(N, n_arms) int64 codes from whether a theorem applies and the failed-premise masks."""
    if not applies:
        return np.full(np.shape(failed), NONE, dtype=np.int64)
    return np.where(np.asarray(failed) == 0, CERTIFIED, VOID).astype(np.int64)


def mount_guard(scene, samples: int = 4097) -> np.ndarray:
    """(n_arms,) a proven lower bound [m] on each mounted first link's exact distance to its
    mount over its joint-0 travel (``inf``: the arm has no mount; ``-inf``: its joint 0 has no
    limit, so the link can reach the mount). > 0 proves the pair apart wherever the joint can be.

    The first link's pose depends on q_0 alone, and its exact distance to the mount (joint
    housing excluded, ``Scene.audit_pairs``) changes by at most ``reach |dq_0|``, ``reach`` the
    distance from the joint to the link's farthest corner. So over ``[lo, hi]`` the distance is
    at least its smallest value on a grid of ``samples`` points, of step h, less ``reach h / 2``.
    """
    from .safety import pair_distance

    out = np.full(len(scene.arms), math.inf)
    shapes = scene.body_shapes()
    for i, arm in enumerate(scene.arms):
        if arm.mount is None:
            continue
        if arm.joint_limits is None:
            out[i] = -math.inf
            continue
        lo, hi = arm.joint_limits[0]
        q0 = np.linspace(lo, hi, samples)
        h = (hi - lo) / (samples - 1)
        length, width = arm.lengths[0], arm.widths[0]
        ob = scene.obstacles[arm.mount]
        base = np.asarray(arm.base, float)
        centers = np.empty((samples, 2, 2))
        centers[:, 0] = base + 0.5 * length * np.stack([np.cos(q0), np.sin(q0)], axis=-1)
        centers[:, 1] = ob.center
        angles = np.stack([q0, np.full(samples, ob.angle)], axis=-1)
        sizes = np.array([[length, width], [ob.length, ob.width]])
        d = pair_distance(centers, angles, sizes, [[0, 1]], trim=[0.5 * width],
                          shapes=np.array([0, shapes[scene.n_links + arm.mount]]))[:, 0]
        out[i] = float(d.min()) - math.hypot(length, 0.5 * width) * h / 2
    return out
