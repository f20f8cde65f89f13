"""The paper's PD law, eq. (6a) without its avoidance sum (the shield adds that).

eq. (6a): ``tau_i = g_i - A_i (q_i - q_i^d) - B_i dq_i + tau_avoid_i``. ``PDAgent``
implements the PD part; the simulator adds gravity compensation and the shield the avoidance sum.
It lives in the package because ``paper`` and ``video`` use it; ``agents.pd`` re-exports it.
"""

from __future__ import annotations

import numpy as np

from .scene import Scene

MODES = ("impedance", "torque")


def pd_torque(A, B, q, dq, target) -> np.ndarray:
    """Eq. (6a)'s PD part, ``-A (q - q^d) - B dq`` [N m], elementwise over (..., nq) arrays: the
    agent's torque mode and the simulators' impedance law in numpy (the compiled kernel's is
    ``kernel._accel``, held to these at 1e-12 by tests/test_kernel.py)."""
    return -A * (np.asarray(q) - target) - B * np.asarray(dq)


class PDAgent:
    """tau_i = -A_i (q_i - q_i^d) - B_i dq_i, eq. (6a) minus g_i and the shield terms.

    mode ``"impedance"``: ``act`` returns the joint target q^d, and the simulator applies
    ``-A (q - q^d) - B dq`` at the integrator rate (the paper's law, exactly).
    mode ``"torque"``: ``act`` returns the PD torque at the sampled state; the simulator
    holds it over ``ctrl_dt``. With the paper's gains this sampled PD is unstable at
    ctrl_dt = 0.01 s (DESIGN.md 2c): use it with a small ctrl_dt or prefer impedance.

    goals, stiffness, damping: flat (nq,) arrays or per-arm sequences; default the scene's.
    ``action(obs, env)`` acts in an env, toward that episode's goals.
    """

    def __init__(self, scene: Scene, mode: str = "impedance", goals=None, stiffness=None, damping=None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.scene = scene
        self.mode = mode
        self.goal = self._vector(goals if goals is not None else scene.goals, "goals")
        if mode == "torque":
            A, B = scene.gain_vectors() if stiffness is None or damping is None else (None, None)
            self.A = self._vector(stiffness, "stiffness") if stiffness is not None else A
            self.B = self._vector(damping, "damping") if damping is not None else B
            if np.any(self.A <= 0) or np.any(self.B <= 0):
                raise ValueError("stiffness and damping must be > 0 (positive-definite diagonal A and B)")

    def _vector(self, v, name) -> np.ndarray:
        if v is None:
            raise ValueError(f"{name} is required: the scene has none")
        if len(v) == len(self.scene.arms) and np.ndim(v[0]) == 1:
            return self.scene.flat(v, name)
        arr = np.asarray(v, dtype=float)
        if arr.shape != (self.scene.nq,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be {self.scene.nq} finite numbers, got {v!r}")
        return arr

    def act(self, q, dq, goal=None) -> np.ndarray:
        """The command for state (q, dq), both flat (nq,): q^d (impedance) or the PD torque;
        toward ``goal`` (flat (nq,)) if given, else the agent's goals."""
        goal = self.goal if goal is None else np.asarray(goal, dtype=float)
        if self.mode == "impedance":
            return goal.copy()
        return pd_torque(self.A, self.B, q, dq, goal)

    def action(self, obs, env) -> np.ndarray:
        """The agents' common interface (``SB3Agent`` has it too): the normalized flat action
        for ``apf_envs/PlanarArms-v0`` env ``env`` (unwrapped) at its current state, the PD law
        toward the episode's goals (``obs`` is not needed)."""
        q, dq = np.concatenate(env.joint_angles()), np.concatenate(env.joint_velocities())
        return env.to_action(self.act(q, dq, goal=np.concatenate(env.goals())))
