"""The braking theorem's invariance, from the safe set's boundary, against a reference
integrator (issue 23, items 3 and 6): states placed exactly on the boundary of S (a braking
margin of 0), moving at the fastest approach to the body that sets it (the steepest descent of
that clearance in the kinetic-energy metric), are braked by the compiled brake law (``kernel.BRAKE``,
the torque limits applied) and integrated by scipy's Radau at 1e-10; the margin, from the tests'
oracle geometry, stays >= 0 at every instant until rest. A safe set built on a stop promised in
half its travel is left by the same construction."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from benchmarks.sampled_data import _margin, _rhs, boundary_state
from tests.oracle import dynamics as odyn

STATES = 6
DENSE = 60


def _braked_min_margin(core, gov, brake_gov, y0):
    """The smallest margin (of ``gov``'s safe set) along the reference integration of the brake
    with ``brake_gov``'s gains, from y0 until rest, at DENSE instants."""
    sim = core.sim
    act = np.zeros(core.scene.nq)
    act[:2] = brake_gov.brake_action
    f = _rhs(sim, sim._governor_model, kernel.BRAKE, act)
    nq = core.scene.nq
    t_end = odyn.scene_speed(core.scene, y0[:nq], y0[nq:2 * nq]) / brake_gov.kappa_net + 20.0 / brake_gov.k_max
    sol = solve_ivp(f, (0.0, t_end), y0, method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
    assert sol.success
    return min(_margin(core, gov, core.scene, sol.sol(t)) for t in np.linspace(0.0, t_end, DENSE))


@pytest.fixture(scope="module")
def governed():
    env = gym.make("apf_envs/PlanarArms-v0", task="random", limits=True, governor="braking", control="torque",
                   shield=None)
    env.reset(seed=0)
    core = env.unwrapped._task
    return core, core.governor


def test_the_brake_keeps_boundary_states_in_the_safe_set(governed):
    """Paper preset, preset limits, no shield: every margin >= -1e-7 until rest (measured: the
    smallest is within rounding of 0, at the start)."""
    core, gov = governed
    rng = np.random.default_rng(0)
    worst = math.inf
    for _ in range(STATES):
        y0 = boundary_state(core, gov, rng)
        assert abs(_margin(core, gov, core.scene, y0)) < 1e-6  # on the boundary
        worst = min(worst, _braked_min_margin(core, gov, gov, y0))
    assert worst >= -1e-7, worst


def test_a_stop_promised_in_half_its_travel_is_left_from_its_boundary(governed):
    """The mutant S(KE) / 2 (``kappa_net`` doubled in the stopping distance, the brake itself
    unchanged): the same construction on the boundary of the mutant's S, braked by the true
    brake, leaves it. (The worst-case bound mutants, kappa x 1.5 and alpha x 0.25, are caught by
    ``test_braking_bounds.py``: from these states the brake kappa x 1.5 asks for is not clipped,
    and the steepest approach runs at under a quarter of the alpha bound.)"""
    core, gov = governed
    wrong = copy.copy(gov)
    wrong.kappa_net = 2.0 * gov.kappa_net
    rng = np.random.default_rng(0)
    worst = math.inf
    for _ in range(STATES):
        y0 = boundary_state(core, wrong, rng)
        worst = min(worst, _braked_min_margin(core, wrong, gov, y0))
    assert worst < -1e-4, worst
