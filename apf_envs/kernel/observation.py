"""Stage 7, the observation: every arm's features written into preallocated arrays
(``observe_batch``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import prange

from .common import _jit, O_COS, O_SIN, O_X, O_Y, _threads
from .dynamics import _kinematics, _new_kin


# Observation features (``envs.observation``): one number per program row (feature, index, arm).
F_SIN_Q, F_COS_Q, F_DQ, F_SIN_GOAL, F_COS_GOAL, F_ERROR, F_X, F_Y, F_SIN_PHI, F_COS_PHI, F_CLEARANCE = range(11)


@_jit(borrow=True)
def _fill(prog, out, y, goal, sgap, kin, bases, obs, index, rho):
    """One observation vector ``out`` from its program (M, 3) rows (feature, index, arm):
    joint features of joint ``index`` (sin, cos of q and of the goal; dq and q - goal clipped
    to index.dq_max, index.err_max); pose features of body ``index`` relative to arm
    ``arm``'s base (x, y; sin, cos of its angle); the clearance clip((D - r) / rho, -1, 1) of
    scene pair ``index``."""
    nq = goal.shape[0]
    dq_max, err_max = index.dq_max, index.err_max
    for m in range(prog.shape[0]):
        f, k, i = prog[m, 0], prog[m, 1], prog[m, 2]
        if f == F_SIN_Q:
            v = math.sin(y[k])
        elif f == F_COS_Q:
            v = math.cos(y[k])
        elif f == F_DQ:
            v = min(max(y[nq + k], -dq_max), dq_max)
        elif f == F_SIN_GOAL:
            v = math.sin(goal[k])
        elif f == F_COS_GOAL:
            v = math.cos(goal[k])
        elif f == F_ERROR:
            v = min(max(y[k] - goal[k], -err_max), err_max)
        elif f == F_CLEARANCE:
            v = min(max(sgap[k] / rho, -1.0), 1.0)
        elif f == F_X:
            v = (kin.cx[k] if k < nq else obs[k - nq, O_X]) - bases[i, 0]
        elif f == F_Y:
            v = (kin.cy[k] if k < nq else obs[k - nq, O_Y]) - bases[i, 1]
        elif k < nq:  # a link's sin, cos phi: _kinematics's, the same libm calls on the same angle
            v = kin.uy[k] if f == F_SIN_PHI else kin.ux[k]
        else:
            bp = math.atan2(obs[k - nq, O_SIN], obs[k - nq, O_COS])
            v = math.sin(bp) if f == F_SIN_PHI else math.cos(bp)
        out[m] = v


@_jit  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _observe(b, model, world, index, data):
    """Env b's observations (every arm's, concatenated along OBS[b]) and global state from the
    programs of ``envs.observation`` (index: an ``ObsIndex``; data: an ``ObsData``)."""
    nq = model.lengths.shape[0]
    y = data.Y[b]
    kin = _new_kin(nq)
    _kinematics(y[:nq], model.arm_start, model.lengths, world.bases[b], kin)
    goal, sgap, bases, obs = data.GOAL[b], data.SGAP[b], world.bases[b], world.obs[b]
    _fill(index.obs_prog, data.OBS[b], y, goal, sgap, kin, bases, obs, index, model.rho)
    _fill(index.state_prog, data.STATE[b], y, goal, sgap, kin, bases, obs, index, model.rho)


@_jit
def _observe_serial(mask, model, world, index, data):
    for b in range(mask.shape[0]):
        if mask[b]:
            _observe(b, model, world, index, data)


@_jit(parallel=True)
def _observe_parallel(mask, model, world, index, data):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _observe(b, model, world, index, data)


class ObsIndex(NamedTuple):
    """The observation programs (``envs.observation``): obs_prog (M, 3) int64 rows (feature,
    index, arm) of every arm's observation, concatenated; state_prog, the global state's;
    dq_max, err_max: the clips of velocities [rad/s] and errors [rad]."""

    obs_prog: np.ndarray
    state_prog: np.ndarray
    dq_max: float
    err_max: float


class ObsData(NamedTuple):
    """Observation inputs and outputs, N leading: Y, GOAL (N, nq), SGAP (N, P); OBS (N, sum of
    the arms' observation sizes), STATE (N, state size) float32."""

    Y: np.ndarray
    GOAL: np.ndarray
    SGAP: np.ndarray
    OBS: np.ndarray
    STATE: np.ndarray


def observe_batch(mask, model, world, index, data):
    """``_observe`` for the masked envs (into data.OBS, data.STATE)."""
    (_observe_parallel if _threads(mask) else _observe_serial)(mask, model, world, index, data)
