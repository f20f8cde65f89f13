"""The plant the controller does not know exactly: disturbances, model mismatch, sensor and
estimation noise, actuation delay (the env options ``disturbance``, ``mismatch``, ``noise``,
``action_delay``; ``shield_margin`` is the robust margin that answers them).

Every option is off by default; off, nothing is drawn and the envs run bit for bit as without
it. On, each env draws from a generator of its own, seeded at every reset from the env's
generator (one draw, after the task's start and goal), so an episode's start does not depend on
the options and two envs never share a stream.

- ``Disturbance``: an external joint torque on the plant, one of ``DISTURBANCE_KINDS``, at most
  ``magnitude`` [N m] on every joint, held over each control period (evaluated at its start).
- ``Mismatch``: per episode, the plant's link masses, centres of mass, inertias and joint
  friction drawn from ranges; the controller (gravity compensation, the PD law, the shield, the
  certificate) keeps the scene's nominal model.
- ``Noise``: Gaussian noise on the q and dq the policy observes (every observation feature
  computed from them), and on the q the shield sees (held over each control period).

The certificate (DESIGN.md 3, ``docs/robustness.md``) survives a disturbance bounded by ``bound``
per joint: sqrt(L) grows by at most ``ctrl_dt (|tau| + sqrt(nq) bound) / sqrt(2 lambda_min)``
per period, so ``certified_floor`` is computed from that bound, and the certificate also asks
that the period's disturbance kept to it (``apf_envs.certificate``: "void", premise
``disturbance``, otherwise). Mismatch and estimation noise break the premise that the controller
evaluates L with the plant's own model and state: with either, the certificate is "void"
(premise ``model``), and ``shield_margin`` is the robust option whose effect the robustness
sweep measures.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .worlds import check_range, dataclass_of

__all__ = ["DISTURBANCE_KINDS", "DELAY_UNITS", "Disturbance", "Mismatch", "Noise", "Plant", "disturbance_of",
           "mismatch_of", "noise_of"]

DISTURBANCE_KINDS = ("impulse", "step", "uniform", "white_noise", "brownian", "periodic", "state_dependent")
DELAY_UNITS = ("period", "step")


def _number(owner: str, name: str, value, low: float = 0.0, strict: bool = False) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > low if strict else value >= low)
    if not ok:
        raise ValueError(f"{owner}.{name} must be a finite number {'>' if strict else '>='} {low:g}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Disturbance:
    """An external joint torque on every joint of every arm [N m], held over each control
    period and evaluated at its start time t (seconds since the reset):

    - ``impulse``: ``magnitude * s`` for ``start <= t < start + duration``, else 0; s a random sign per
      joint, drawn per episode.
    - ``step``: ``magnitude * s`` for ``t >= start``.
    - ``uniform``: uniform in [-magnitude, magnitude], drawn per joint per period.
    - ``white_noise``: Gaussian with standard deviation ``std`` (default magnitude / 3), clipped to
      +-magnitude, per joint per period.
    - ``brownian``: a random walk d += N(0, std^2 ctrl_dt) per period from 0 (``std`` default
      magnitude, in N m / sqrt(s)), clipped to +-magnitude.
    - ``periodic``: ``magnitude * sin(2 pi frequency t + phase)``, phase uniform per joint per episode.
    - ``state_dependent``: ``magnitude * tanh(dq / speed)``: it pushes each joint along its motion
      (it puts energy in: the worst case for an energy certificate).

    ``bound``: the per-joint bound [N m] the certificate assumes (default: ``magnitude``); a bound
    below the magnitude makes ``certificate_holds`` report the premise failing.
    """

    kind: str
    magnitude: float
    start: float = 1.0
    duration: float = 0.25
    std: float | None = None
    frequency: float = 1.0
    speed: float = 1.0
    bound: float | None = None

    def __post_init__(self):
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(f"disturbance.kind must be one of {DISTURBANCE_KINDS}, got {self.kind!r}")
        for name in ("magnitude", "start"):
            _number("disturbance", name, getattr(self, name))
        for name in ("duration", "frequency", "speed"):
            _number("disturbance", name, getattr(self, name), strict=True)
        for name in ("std", "bound"):
            if getattr(self, name) is not None:
                _number("disturbance", name, getattr(self, name))
        default_std = self.magnitude / 3.0 if self.kind == "white_noise" else self.magnitude
        object.__setattr__(self, "std", float(default_std if self.std is None else self.std))
        object.__setattr__(self, "bound", float(self.magnitude if self.bound is None else self.bound))
        object.__setattr__(self, "magnitude", float(self.magnitude))


@dataclass(frozen=True)
class Mismatch:
    """Uniform ranges the plant is drawn from per episode (one draw per link or joint, from the
    env's own generator), while the controller keeps the scene's model:

    mass_scale, inertia_scale: factors on each link's mass and inertia (> 0); com: the centre of
    mass along each link as a fraction of its length (in [0, 1]; the model's is 0.5); viscous
    [N m s/rad] and coulomb [N m]: joint friction ``viscous dq + coulomb tanh(dq / 0.05)`` (>= 0).
    The defaults are the identity.
    """

    mass_scale: tuple[float, float] = (1.0, 1.0)
    inertia_scale: tuple[float, float] = (1.0, 1.0)
    com: tuple[float, float] = (0.5, 0.5)
    viscous: tuple[float, float] = (0.0, 0.0)
    coulomb: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        for name in ("mass_scale", "inertia_scale"):
            object.__setattr__(self, name, check_range("mismatch", name, getattr(self, name), scale=True))
        object.__setattr__(self, "com", check_range("mismatch", "com", self.com, 0.0, 1.0))
        for name in ("viscous", "coulomb"):
            object.__setattr__(self, name, check_range("mismatch", name, getattr(self, name), 0.0))


@dataclass(frozen=True)
class Noise:
    """Gaussian noise, standard deviations: ``obs_q`` [rad] and ``obs_dq`` [rad/s] on what the
    policy observes (drawn per step, per joint; every observation and ``state()`` feature computed
    from q or dq sees it; the clearances and the rewards come from the true state), ``est_q``
    [rad] on the q the shield evaluates (drawn per control period, held over it)."""

    obs_q: float = 0.0
    obs_dq: float = 0.0
    est_q: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _number("noise", f.name, getattr(self, f.name)))


def disturbance_of(value) -> Disturbance | None:
    """``disturbance`` as the envs accept it: None (off), a ``Disturbance`` or a dict of its fields."""
    return dataclass_of(Disturbance, "disturbance", value)


def mismatch_of(value) -> Mismatch | None:
    """``mismatch`` as the envs accept it: None (off), a ``Mismatch`` or a dict of its ranges."""
    return dataclass_of(Mismatch, "mismatch", value, "range")


def noise_of(value) -> Noise | None:
    """``noise`` as the envs accept it: None (off), a ``Noise`` or a dict of its fields."""
    return dataclass_of(Noise, "noise", value)


class Plant:
    """The per-env state of the options for N envs of one scene: each env's generator, the
    disturbance's per-episode draws (signs, phases, the random walk) and the delayed commands.

    ``reset(rngs, idx, hold)`` starts the envs idx (hold: (len(idx), nq), the command a = 0 gives);
    ``period(t, dq, cmd, mask)`` returns (the command to apply this period, the one the period's
    first ``split`` integrator steps apply, the external torque), one control period on.
    """

    def __init__(self, nq: int, num_envs: int, ctrl_dt: float, substeps: int, disturbance: Disturbance | None,
                 mismatch: Mismatch | None, noise: Noise | None, delay: int, unit: str):
        self.nq, self.N, self.ctrl_dt = nq, num_envs, ctrl_dt
        self.disturbance, self.mismatch, self.noise = disturbance, mismatch, noise
        total = delay * (substeps if unit == "period" else 1)  # in integrator steps
        self.delay_periods, self.split = divmod(total, substeps)  # whole periods, then steps into the period
        self.rngs = [np.random.default_rng(0) for _ in range(num_envs)]
        self.sign = np.ones((num_envs, nq))
        self.phase = np.zeros((num_envs, nq))
        self.walk = np.zeros((num_envs, nq))
        self.queue = np.zeros((num_envs, self.delay_periods + 1, nq))  # [0] the oldest

    @property
    def draws(self) -> bool:
        return self.disturbance is not None or self.mismatch is not None or self.noise is not None

    def reset(self, rngs, idx, hold) -> None:
        for row, b in enumerate(idx):
            if self.draws:
                self.rngs[b] = np.random.default_rng(int(rngs[b].integers(2 ** 63)))
            self.queue[b] = hold[row]
        if self.disturbance is not None:
            for b in idx:
                rng = self.rngs[b]
                self.sign[b] = rng.choice((-1.0, 1.0), size=self.nq)
                self.phase[b] = rng.uniform(0.0, 2 * math.pi, size=self.nq)
            self.walk[idx] = 0.0

    def draw_plant(self, b: int, masses, inertias):
        """Env b's plant (masses, inertias, com, friction (2, nq)) from ``mismatch``."""
        m, rng, n = self.mismatch, self.rngs[b], self.nq
        return (np.asarray(masses) * rng.uniform(*m.mass_scale, size=n),
                np.asarray(inertias) * rng.uniform(*m.inertia_scale, size=n), rng.uniform(*m.com, size=n),
                np.stack([rng.uniform(*m.viscous, size=n), rng.uniform(*m.coulomb, size=n)]))

    def commands(self, cmd, mask) -> tuple[np.ndarray, np.ndarray]:
        """(this period's command, the command its first ``split`` steps apply), pushing ``cmd``
        (N, nq) into the masked envs' queues: with a delay of p periods and s steps, the period
        starts with the command of p + 1 periods ago for s steps, then applies the one of p ago."""
        if self.delay_periods == 0 and self.split == 0:
            return cmd, cmd
        q = self.queue
        first = q[:, 0].copy() if self.split else None
        q[mask, :-1] = q[mask, 1:]
        q[mask, -1] = cmd[mask]
        now = q[:, 0].copy()
        return now, (first if first is not None else now)

    def external(self, t, dq, mask) -> np.ndarray:
        """(N, nq) the disturbance over the masked envs' periods starting at times t (N,) [s]."""
        d, N, n = self.disturbance, self.N, self.nq
        out = np.zeros((N, n))
        idx = np.flatnonzero(mask)
        kind, mag = d.kind, d.magnitude
        if kind == "impulse":
            on = (t >= d.start) & (t < d.start + d.duration)
            out[idx] = np.where(on[idx, None], mag * self.sign[idx], 0.0)
        elif kind == "step":
            out[idx] = np.where((t >= d.start)[idx, None], mag * self.sign[idx], 0.0)
        elif kind == "uniform":
            for b in idx:
                out[b] = self.rngs[b].uniform(-mag, mag, size=n)
        elif kind == "white_noise":
            for b in idx:
                out[b] = np.clip(self.rngs[b].normal(0.0, d.std, size=n), -mag, mag)
        elif kind == "brownian":
            for b in idx:
                self.walk[b] = np.clip(self.walk[b] + self.rngs[b].normal(0.0, d.std * math.sqrt(self.ctrl_dt), n),
                                       -mag, mag)
            out[idx] = self.walk[idx]
        elif kind == "periodic":
            out[idx] = mag * np.sin(2 * math.pi * d.frequency * t[idx, None] + self.phase[idx])
        else:  # state_dependent
            out[idx] = mag * np.tanh(dq[idx] / d.speed)
        return out

    def gaussian(self, std: float, mask, shape_tail: int) -> np.ndarray:
        """(N, shape_tail) N(0, std^2) for the masked envs (0 elsewhere), each from its own generator."""
        out = np.zeros((self.N, shape_tail))
        if std > 0:
            for b in np.flatnonzero(mask):
                out[b] = self.rngs[b].normal(0.0, std, size=shape_tail)
        return out
