"""Closed-loop integration: eq. (3) under tau = g(q) + tau_avoid(q) + tau_policy.

Two rates (DESIGN.md 2c, 3b): a policy acts every ``ctrl_dt``; the integrator steps
at ``sim_dt``. Everything the safety proof relies on, gravity compensation, the shield
and the impedance term ``-A (q - q_target) - B dq``, is evaluated inside the step at
every integrator stage; only the policy's own action (the target, or the torque) is
held over ``ctrl_dt``.

Integrators:

- ``"fast"``: classical RK4 at ``sim_dt`` (default 5 ms, chosen by measurement: see
  the README). With a shield, a step any of whose stages puts a guarded pair at
  ``D <= r`` (or yields a non-finite state) is rejected and retried as two half
  steps, down to ``sim_dt / 2**max_halvings``; a step that cannot be made safe
  raises ``UnsafeStepError``, never returns an unsafe state. A step is also
  rejected when it breaks the Lyapunov balance ``L - supplied`` by more than
  ``energy_tol`` (relative, per step): near a stiff barrier that is what makes the
  scheme take smaller steps only where it must.
- ``"reference"``: scipy ``solve_ivp`` (Radau, rtol = atol = 1e-10 by default) over
  each control period, with a terminal event at ``min(D - r) = 0``.

The state carries one more number than (q, dq): the energy the policy and damping
have supplied, ``int dq^T (tau_policy + A e) dt`` in impedance mode (= -int dq^T B dq
for a fixed target) and ``int dq^T tau_policy dt`` in torque mode, so the Lyapunov
balance ``L(t) - L(0) - supplied(t) = 0`` can be checked on any run.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .dynamics import coriolis, forward_kinematics, gravity, mass_matrix, mass_matrix_lower_bound
from .scene import Scene
from .shield import ShieldOutput, make_shield

__all__ = ["CONTROL_MODES", "DEFAULT_CTRL_DT", "DEFAULT_SIM_DT", "INTEGRATORS", "Simulator", "StepInfo", "Terms", "UnsafeStepError"]

CONTROL_MODES = ("impedance", "torque")
# Defaults chosen by measurement against the reference on the paper scene (README,
# "Choosing the integrator"; benchmarks/integrator_sweep.py).
DEFAULT_CTRL_DT = 0.01
DEFAULT_SIM_DT = 0.005
INTEGRATORS = ("fast", "reference")


class UnsafeStepError(RuntimeError):
    """Raised when no step, however small, keeps every guarded pair outside its barrier."""


class Terms(NamedTuple):
    """Everything at one state that does not depend on the action."""

    M: list  # per arm (n_i, n_i)
    coriolis: np.ndarray  # (nq,) C(q, dq) dq
    kins: list  # per arm Kinematics
    shield: ShieldOutput | None


class StepInfo(NamedTuple):
    """What one control period did: accepted integrator steps, rejected ones, the smallest
    guarded gap min(D - r) [m] seen at any accepted step (inf without a shield), and per arm
    the largest shield torque norm ||tau_avoid_i|| [N m] at the period's start and at the end
    of every accepted step (the reference integrator: start and end), (n_arms,)."""

    steps: int
    rejected: int
    min_gap: float
    peak_shield_torque: np.ndarray


class Simulator:
    """One scene, one shield, one control mode, one integrator.

    scene: the ``Scene``; shield: ``"apf"``, ``"spheres"``, None (or a shield object);
    control: ``"impedance"`` (action = joint target q_target [rad], (nq,)) or ``"torque"``
    (action = tau_policy [N m], (nq,)); gains A, B: ``scene.stiffness`` / ``scene.damping``
    (needed in impedance mode); ctrl_dt, sim_dt [s]: control period and integrator step
    (ctrl_dt must be a whole multiple of sim_dt); integrator: ``"fast"`` or ``"reference"``.
    """

    def __init__(
        self,
        scene: Scene,
        shield="apf",
        control: str = "impedance",
        ctrl_dt: float = DEFAULT_CTRL_DT,
        sim_dt: float = DEFAULT_SIM_DT,
        integrator: str = "fast",
        rtol: float = 1e-10,
        atol: float = 1e-10,
        max_halvings: int = 16,
        energy_tol: float = 1e-6,
    ):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
        if control not in CONTROL_MODES:
            raise ValueError(f"control must be one of {CONTROL_MODES}, got {control!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        for name, v in (("ctrl_dt", ctrl_dt), ("sim_dt", sim_dt), ("rtol", rtol), ("atol", atol),
                        ("energy_tol", energy_tol)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        substeps = ctrl_dt / sim_dt
        if abs(substeps - round(substeps)) > 1e-9 * substeps or round(substeps) < 1:
            raise ValueError(f"ctrl_dt ({ctrl_dt}) must be a whole multiple of sim_dt ({sim_dt})")
        if not (isinstance(max_halvings, int) and 0 <= max_halvings <= 40):
            raise ValueError(f"max_halvings must be an integer in [0, 40], got {max_halvings!r}")
        self.scene = scene
        self.shield = make_shield(scene, shield)
        self.control = control
        self.ctrl_dt = float(ctrl_dt)
        self.sim_dt = float(sim_dt)
        self.substeps = int(round(substeps))
        self.integrator = integrator
        self.rtol, self.atol = float(rtol), float(atol)
        self.max_halvings = max_halvings
        self.energy_tol = float(energy_tol)
        nq = scene.nq
        if control == "impedance":
            self.A, self.B = scene.gain_vectors()
        else:
            self.A, self.B = np.zeros(nq), np.zeros(nq)
        self._slices = scene.arm_slices
        self._lambda_min = min(mass_matrix_lower_bound(arm) for arm in scene.arms)
        self.t = 0.0
        self._y = None
        self._terms = None
        self.shield_evaluations = 0  # every evaluation, in accepted and rejected steps alike

    # -- state --------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self._y[: self.scene.nq].copy()

    @property
    def dq(self) -> np.ndarray:
        nq = self.scene.nq
        return self._y[nq: 2 * nq].copy()

    @property
    def supplied(self) -> float:
        """Energy supplied by the policy and damping since reset [J] (see module docstring)."""
        return float(self._y[-1])

    def reset(self, q=None, dq=None) -> None:
        """Set the state (default: ``scene.initial``, at rest); refuse one already unsafe."""
        scene = self.scene
        if q is None:
            if scene.initial is None:
                raise ValueError("q is required: this scene has no initial configuration")
            q = scene.initial
        q = self._vector(q, "q")
        dq = np.zeros(scene.nq) if dq is None else self._vector(dq, "dq")
        self.shield_evaluations = 0
        terms = self.terms(q, dq)
        if terms.shield is not None and terms.shield.gap.size:
            k = int(np.argmin(terms.shield.gap))
            gap = float(terms.shield.gap[k])
            if not gap > 0:
                raise ValueError(
                    f"initial configuration is unsafe: pair {self.shield.pair_name(k)} has clearance "
                    f"D - r = {gap:.6g} m (must be > 0 for every guarded pair)"
                )
        self._y = np.concatenate((q, dq, [0.0]))
        self._terms = terms
        self.t, self._k = 0.0, 0

    def _vector(self, v, name) -> np.ndarray:
        nq = self.scene.nq
        if isinstance(v, (list, tuple)) and len(v) == len(self.scene.arms) and len(v) != nq:
            v = self.scene.flat(v, name)
        arr = np.asarray(v, dtype=float)
        if arr.shape != (nq,):
            raise ValueError(f"{name} must have shape ({nq},) (all arms' joints concatenated), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
        return arr

    def check_action(self, action) -> np.ndarray:
        """Validate an action: shape (nq,), finite. Raises ValueError, never clips."""
        what = "joint target q_target" if self.control == "impedance" else "policy torque"
        return self._vector(action, f"action ({what})")

    # -- the closed loop ----------------------------------------------------
    def terms(self, q, dq) -> Terms:
        """M, C dq, the kinematics and the shield at (q, dq)."""
        kins, Ms, cor = [], [], []
        for arm, s in zip(self.scene.arms, self._slices):
            kin = forward_kinematics(arm, q[s])
            kins.append(kin)
            Ms.append(mass_matrix(arm, q[s], kin))
            cor.append(coriolis(arm, q[s], dq[s], kin))
        shield = None
        if self.shield is not None:
            shield = self.shield.evaluate(kins)
            self.shield_evaluations += 1
        return Terms(Ms, np.concatenate(cor), kins, shield)

    def gravity_torque(self, terms: Terms) -> np.ndarray:
        """g(q) of every arm, (nq,) [N m], at the state of ``terms``."""
        return np.concatenate([gravity(arm, None, self.scene.gravity, kin)
                               for arm, kin in zip(self.scene.arms, terms.kins)])

    def _terms_at(self, q, dq):
        """Terms at (q, dq); at the current state (both None) the cached ones."""
        nq = self.scene.nq
        if q is None and dq is None:
            return self._terms, self._y[:nq], self._y[nq: 2 * nq]
        q = self._y[:nq] if q is None else np.asarray(q, dtype=float)
        dq = self._y[nq: 2 * nq] if dq is None else np.asarray(dq, dtype=float)
        return self.terms(q, dq), q, dq

    @property
    def current_terms(self) -> Terms:
        """M, C dq, kinematics and the shield output at the current state (no re-evaluation)."""
        return self._terms

    def policy_torque(self, q, dq, action) -> np.ndarray:
        """tau_policy: -A (q - q_target) - B dq (impedance) or the action itself (torque)."""
        if self.control == "impedance":
            return -self.A * (q - action) - self.B * dq
        return action

    def torques(self, action, q=None, dq=None) -> dict:
        """The torque split at the current (or given) state: total, gravity, shield, policy [N m]."""
        terms, q, dq = self._terms_at(q, dq)
        pol = self.policy_torque(q, dq, action)
        sh = terms.shield.torque if terms.shield is not None else np.zeros_like(pol)
        g = self.gravity_torque(terms)
        return {"total": g + sh + pol, "gravity": g, "shield": sh, "policy": pol}

    def lyapunov(self, action, q=None, dq=None) -> float:
        """L = 1/2 dq^T M dq + W (+ 1/2 e^T A e in impedance mode, e = q - q_target) [J]."""
        terms, q, dq = self._terms_at(q, dq)
        return self._lyapunov(np.concatenate((q, dq)), action, terms)

    def energy_bound(self, action) -> float:
        """An upper bound on L, hence on every avoidance function V, over the next control
        period with ``action`` held from the current state (DESIGN.md 3) [J].

        impedance: dL/dt = -dq^T B dq <= 0 for a fixed target, so L stays below its value now,
        computed with the new target. torque: dL/dt = dq^T tau <= |dq| |tau| and
        |dq| <= sqrt(2 L / lambda_min), lambda_min from ``mass_matrix_lower_bound``, so
        sqrt(L) grows by at most ctrl_dt |tau| / sqrt(2 lambda_min).
        """
        action = self.check_action(action)
        L = self.lyapunov(action)
        if self.control == "impedance":
            return L
        root = math.sqrt(max(L, 0.0)) + self.ctrl_dt * float(np.linalg.norm(action)) / math.sqrt(2 * self._lambda_min)
        return root * root

    def _lyapunov(self, y, action, terms: Terms) -> float:
        nq = self.scene.nq
        q, dq = y[:nq], y[nq: 2 * nq]
        ke = sum(0.5 * dq[s] @ M @ dq[s] for M, s in zip(terms.M, self._slices))
        W = float(terms.shield.potential) if terms.shield is not None else 0.0
        e = q - action if self.control == "impedance" else 0.0 * q
        return float(ke + W + 0.5 * np.sum(self.A * e * e))

    def _deriv(self, y, action, terms: Terms) -> np.ndarray:
        nq = self.scene.nq
        q, dq = y[:nq], y[nq: 2 * nq]
        pol = self.policy_torque(q, dq, action)
        # tau = g + tau_avoid + tau_policy and eq. (3) has -g: gravity compensation is exact,
        # so M ddq = tau_avoid + tau_policy - C dq (g is computed only to report torques).
        rhs = pol - terms.coriolis
        if terms.shield is not None:
            rhs = rhs + terms.shield.torque
        ddq = np.concatenate([np.linalg.solve(M, rhs[s]) for M, s in zip(terms.M, self._slices)])
        power = dq @ (pol + self.A * (q - action)) if self.control == "impedance" else dq @ pol
        return np.concatenate((dq, ddq, [power]))

    def rhs(self, y, action) -> tuple[np.ndarray, Terms]:
        nq = self.scene.nq
        terms = self.terms(y[:nq], y[nq: 2 * nq])
        return self._deriv(y, action, terms), terms

    # -- stepping -------------------------------------------------------------
    def step(self, action) -> StepInfo:
        """Advance one control period with the action held."""
        if self._y is None:
            raise RuntimeError("call reset() before step()")
        action = self.check_action(action)
        if self.integrator == "fast":
            return self._step_fast(action)
        return self._step_reference(action)

    def _safe(self, terms: Terms, y) -> bool:
        if not np.all(np.isfinite(y)):
            return False
        if terms.shield is None:
            return True
        return bool(terms.shield.gap.size == 0 or np.min(terms.shield.gap) > 0)

    def _try_rk4(self, y, h, action, terms1):
        """One RK4 step; returns (y_new, terms at y_new) or None if any stage is unsafe."""
        with np.errstate(all="ignore"):  # a blown-up trial step is rejected below, not warned about
            return self._rk4(y, h, action, terms1)

    def _rk4(self, y, h, action, terms1):
        k = [self._deriv(y, action, terms1)]
        for c in (0.5, 0.5, 1.0):
            y_stage = y + c * h * k[-1]
            k_stage, t_stage = self.rhs(y_stage, action)
            if not self._safe(t_stage, y_stage):
                return None
            k.append(k_stage)
        y_new = y + (h / 6.0) * (k[0] + 2 * k[1] + 2 * k[2] + k[3])
        nq = self.scene.nq
        t_new = self.terms(y_new[:nq], y_new[nq: 2 * nq]) if np.all(np.isfinite(y_new)) else None
        if t_new is None or not self._safe(t_new, y_new):
            return None
        # The certificate needs L - supplied to stay constant; a step that breaks that balance
        # (an unstable or inaccurate step near a stiff barrier) is rejected like an unsafe one.
        L_old, L_new = self._lyapunov(y, action, terms1), self._lyapunov(y_new, action, t_new)
        drift = (L_new - L_old) - (y_new[-1] - y[-1])
        if not abs(drift) <= self.energy_tol * max(abs(L_old), 1.0):
            return None
        return y_new, t_new

    def _shield_norms(self, terms: Terms) -> np.ndarray:
        if terms.shield is None:
            return np.zeros(len(self._slices))
        return np.array([np.linalg.norm(terms.shield.torque[s]) for s in self._slices])

    def _advance(self, y, terms, h, action, depth, stats):
        out = self._try_rk4(y, h, action, terms)
        if out is not None:
            stats[0] += 1
            if out[1].shield is not None and out[1].shield.gap.size:
                stats[2] = min(stats[2], float(np.min(out[1].shield.gap)))
                stats[3] = np.maximum(stats[3], self._shield_norms(out[1]))
            return out
        stats[1] += 1
        if depth >= self.max_halvings:
            gap = terms.shield.gap if terms.shield is not None else np.array([np.nan])
            k = int(np.nanargmin(gap)) if np.isfinite(gap).any() else 0
            raise UnsafeStepError(
                f"t = {self.t:.6f} s: no step down to {h:.3g} s keeps every guarded pair outside its barrier "
                f"with the Lyapunov balance within energy_tol = {self.energy_tol:g} (closest pair {self.shield.pair_name(k) if self.shield else '-'} at D - r = {gap[k]:.3g} m); "
                "the state was not advanced"
            )
        y, terms = self._advance(y, terms, h / 2, action, depth + 1, stats)
        return self._advance(y, terms, h / 2, action, depth + 1, stats)

    def _step_fast(self, action) -> StepInfo:
        stats = [0, 0, math.inf, self._shield_norms(self._terms)]
        y, terms = self._y, self._terms
        for _ in range(self.substeps):
            y, terms = self._advance(y, terms, self.sim_dt, action, 0, stats)
        self._y, self._terms = y, terms
        self._k += 1
        self.t = self._k * self.ctrl_dt  # no drift from summing ctrl_dt
        return StepInfo(stats[0], stats[1], stats[2], stats[3])

    def _step_reference(self, action) -> StepInfo:
        from scipy.integrate import solve_ivp

        nq = self.scene.nq

        def f(t, y):
            return self.rhs(y, action)[0]

        events = None
        if self.shield is not None:
            def barrier(t, y):
                return float(np.min(self.terms(y[:nq], y[nq: 2 * nq]).shield.gap))

            barrier.terminal = True
            barrier.direction = -1
            events = [barrier]
        sol = solve_ivp(f, (self.t, self.t + self.ctrl_dt), self._y, method="Radau",
                        rtol=self.rtol, atol=self.atol, events=events)
        if sol.status == 1:
            raise UnsafeStepError(f"t = {sol.t[-1]:.6f} s: the reference trajectory reached D - r = 0")
        if not sol.success:
            raise UnsafeStepError(f"t = {self.t:.6f} s: solve_ivp failed: {sol.message}")
        peak = self._shield_norms(self._terms)
        y = sol.y[:, -1]
        terms = self.terms(y[:nq], y[nq: 2 * nq])
        if not self._safe(terms, y):
            raise UnsafeStepError(f"t = {self.t:.6f} s: the reference step ended inside a barrier")
        self._y, self._terms = y, terms
        self._k += 1
        self.t = self._k * self.ctrl_dt  # no drift from summing ctrl_dt
        gap = float(np.min(terms.shield.gap)) if terms.shield is not None and terms.shield.gap.size else math.inf
        return StepInfo(len(sol.t) - 1, 0, gap, np.maximum(peak, self._shield_norms(terms)))
