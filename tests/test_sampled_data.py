"""The governor's sampled-data margin (issue 23, item 3; ``apf_envs.braking``, "Sampled data"),
against the reference integrator: periods started on the safe set's boundary at the fastest
approach (``benchmarks.sampled_data.boundary_state``, the speed scaled by a uniform draw), under a
uniform policy; every kept period re-integrated by Radau at 1e-10 from its start under the law it
ran. The reported margins (the simulated ones less the step-doubling estimate) never exceed the
continuous end's, and are >= 0. A governor that keeps a period on its raw simulated margin, an
env that reports that raw margin, or one whose two runs are the same, fails here."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from benchmarks.sampled_data import _rhs, boundary_state, margins

PERIODS = 60


@pytest.fixture(scope="module", params=[None, "apf"])
def periods(request):
    """(reported (pair, joint), continuous (pair, joint), raw simulated (pair, joint)) of every
    kept period, and the number braked; no shield and the APF (whose barrier the coarse run may
    cross)."""
    env = gym.make("apf_envs/PlanarArms-v0", task="paper", control="torque", tau_max=30.0, limits=True,
                   governor="braking", shield=request.param)
    env.reset(seed=0)
    core = env.unwrapped._task
    sim, gov, scene = core.sim, core.governor, core.scene
    rng = np.random.default_rng(3)
    one = np.ones(1, dtype=bool)
    kept, braked = [], 0
    for _ in range(PERIODS):
        y = sim.state_array
        y[0] = boundary_state(core, gov, rng, speed=float(rng.uniform()))
        sim.restore(y, one)
        y0 = sim.state_array[0].copy()
        a = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
        cmd = core.command(core.check_actions(a[None], ~core.done)[0])[0]  # a done arm's entries are 0
        _, _, term, trunc, info = env.step(a)
        if info["braked"]:
            braked += 1
        else:
            sol = solve_ivp(_rhs(sim, sim._model, kernel.TORQUE, cmd), (0.0, sim.ctrl_dt), y0, method="Radau",
                            rtol=1e-10, atol=1e-10)
            assert sol.success
            reported = (float(info["braking_margin"]), float(info["joint_braking_margin"]))
            raw = margins(gov, scene, sim.state_array[0])
            kept.append((reported, margins(gov, scene, sol.y[:, -1]), raw))
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    return kept, braked


def test_kept_periods_report_no_more_margin_than_the_continuous_plant_has(periods):
    kept, braked = periods
    assert len(kept) >= 10 and braked >= 10, (len(kept), braked)  # both branches ran
    for reported, continuous, _ in kept:
        assert min(reported) >= 0.0  # kept: in S with the estimate to spare
        for r, c in zip(reported, continuous):
            assert r <= c + 1e-9, (reported, continuous)


def test_the_reported_margin_carries_an_estimate(periods):
    """The reported margins are the simulated state's (the oracle's margins of the env's own end
    state) less a positive estimate, of the size of the integration error (measured: under 1 mm)."""
    kept, _ = periods
    estimates = np.array([[s - r for r, s in zip(reported, raw)] for reported, _, raw in kept])
    assert np.all(estimates >= -1e-9)
    assert np.max(estimates[:, 0]) > 1e-9  # the pair margins' estimate is not zero
    assert np.max(estimates) < 1e-3


def test_a_period_its_estimate_does_not_cover_is_braked(monkeypatch):
    """The coarse run's end moved by 0.01 rad on one joint (an estimate of millimetres): every
    period whose simulated margin is below its estimate is braked, so every kept period still
    reports margins >= 0 (a governor that keeps a period on its raw margin reports negative ones)."""
    env = gym.make("apf_envs/PlanarArms-v0", task="paper", control="torque", tau_max=30.0, limits=True,
                   governor="braking", shield=None)
    env.reset(seed=0)
    sim = env.unwrapped._task.sim
    step = sim.step

    def coarse_off(*args, **kwargs):
        info = step(*args, **kwargs)
        if kwargs.get("guard") is False:  # the governor's coarse run
            sim._y[:, 1] += 0.01
        return info

    monkeypatch.setattr(sim, "step", coarse_off)
    rng = np.random.default_rng(0)
    kept = braked = 0
    for _ in range(80):
        _, _, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32))
        if info["braked"]:
            braked += 1
        else:
            kept += 1
            assert info["braking_margin"] >= 0.0 and info["joint_braking_margin"] >= 0.0
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    assert kept >= 5 and braked >= 5, (kept, braked)
