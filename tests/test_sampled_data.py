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


# Two periods from the benchmark's boundary starts (apf, full push, seed 0) where the fine run's
# error exceeded the raw step-doubling difference (by 2.1e-5 m and 1.3e-5 m of pair margin): start
# states (q, dq, supplied) and actions (arm 0's zero: it had reached its goal, and the env gives it
# no torque). ``ESTIMATE_FACTOR`` = 1 reports more margin than the continuous plant has at both, 1.5 at
# one; from 2 up both pass (what sets 10 is the benchmark's worst ratio, docs/limits.md).
FAST_PERIODS = [
    ([2.135414590336629, -0.35440164184570433, 1.4699301643917093, 0.5603613547673967, 1.4179205019175782,
      2.5798192529280954, -0.12429933000645743, -1.4495659201720752, 0.6898120503011959, -2.0032330084022014,
      1.0169165389843942, 0.3923591578531324, -0.0, -0.0, -0.0, -0.0, 0.0],
     [0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0, -1.0]),
    ([1.4787091314142655, -1.7007359829675774, 2.333783683833286, 1.7763956639513334, 1.0092424241663458,
      -0.09595039845496522, -2.036457512155685, -0.07773777690364891, -0.0, -0.0, -0.0, -0.0,
      -0.4478370044016775, 0.9442840643222632, -0.5485194458470116, 0.09791072903513987, 0.0],
     [0.0, 0.0, 0.0, 0.0, 1.0, -1.0, -1.0, -1.0]),
]


@pytest.mark.parametrize("y0, action", FAST_PERIODS)
def test_the_estimate_factor_covers_periods_where_step_doubling_falls_short(y0, action):
    env = gym.make("apf_envs/PlanarArms-v0", task="paper", control="torque", tau_max=30.0, limits=True,
                   governor="braking", shield="apf")
    env.reset(seed=0)
    core = env.unwrapped._task
    sim, gov, scene = core.sim, core.governor, core.scene
    y = sim.state_array
    y[0] = y0
    sim.restore(y, np.ones(1, dtype=bool))
    a = np.array(action, dtype=np.float32)
    cmd = core.command(a[None].astype(float))[0]
    _, _, _, _, info = env.step(a)
    assert not info["braked"]
    sol = solve_ivp(_rhs(sim, sim._model, kernel.TORQUE, cmd), (0.0, sim.ctrl_dt), np.array(y0), method="Radau",
                    rtol=1e-10, atol=1e-10)
    continuous = margins(gov, scene, sol.y[:, -1])
    raw = margins(gov, scene, sim.state_array[0])
    assert continuous[0] < raw[0] - 1e-5  # the simulated end overstates the pair margin by more than 10 um
    assert float(info["braking_margin"]) <= continuous[0] + 1e-9
    assert float(info["joint_braking_margin"]) <= continuous[1] + 1e-9
