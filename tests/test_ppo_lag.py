"""PPO-Lagrangian (train/ppo_lag.py): the multiplier against the budget, the cost GAE, the
saved multiplier and the bad settings."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents import SB3Agent  # noqa: E402
from train import ppo_lag  # noqa: E402
from train.common import SafetyCounter, safety_callback  # noqa: E402

# unshielded: the untrained policy (the PD law plus noise) collides in every episode (~60 steps)
TINY = dict(shield="none", num_envs=4, n_steps=128, batch_size=128, n_epochs=1, progress_bar=False,
            tensorboard=False)
ROLLOUT = 4 * 128


def _rows(run_dir):
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def lag_run(tmp_path_factory):
    """Two rollouts at budget 0: (run dir, safety summary)."""
    run_dir = tmp_path_factory.mktemp("results") / "ppo_lag"
    args = ppo_lag.Args(total_timesteps=2 * ROLLOUT, cost_budget=0.0, run_dir=str(run_dir), snapshot_every=1,
                        **TINY)
    return run_dir, ppo_lag.main(args)


def test_multiplier_rises_over_budget_and_is_logged_and_saved(lag_run):
    """Budget 0 and every episode colliding (cost 1 each): each rollout's Adam step on
    ``-lambda (J_c - 0)`` has a constant gradient -1, so it is ``lambda_lr`` up (Adam's steps
    are ``lr g / |g|`` while ``g`` is constant): lambda = 0.001 + 0.035 k after k rollouts."""
    tmp_path, summary = lag_run
    rows = _rows(tmp_path)
    assert len(rows) == 2 and summary["collisions"] >= summary["episodes"] > 0
    for k, row in enumerate(rows, start=1):
        assert float(row["lagrange/ep_cost_mean"]) == 1.0
        assert math.isclose(float(row["lagrange/multiplier"]), 0.001 + 0.035 * k, rel_tol=1e-5)
    model = ppo_lag.PPOLag.load(tmp_path / "model.zip")
    snapshot = ppo_lag.PPOLag.load(tmp_path / "snapshot.zip")  # the last rollout's: the final model
    assert snapshot.num_timesteps == model.num_timesteps == 2 * ROLLOUT and snapshot.rollouts == 2
    assert snapshot.lagrangian_multiplier == model.lagrangian_multiplier
    assert math.isclose(model.lagrangian_multiplier, float(rows[-1]["lagrange/multiplier"]), rel_tol=1e-6)
    assert model.cost_budget == 0.0 and model.lambda_lr == 0.035 and len(model.ep_cost_buffer) > 0
    record = json.loads((tmp_path / "args.json").read_text())
    assert record["algo"] == "ppo_lag" and record["env_kwargs"]["shield"] is None
    assert record["args"]["cost_budget"] == 0.0 and record["env_kwargs"]["collision_penalty"] == 200.0
    # deployment loads the policy alone (agents/ does not import train/) and acts as the model
    import gymnasium as gym

    agent = SB3Agent(tmp_path)
    env = gym.make("apf_envs/PlanarArms-v0", **agent.env_kwargs)
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(agent.action(obs, env.unwrapped), model.predict(obs, deterministic=True)[0])


def test_report_reuses_the_rows_it_has(lag_run, monkeypatch):
    """The run evaluates under the report's labels; ``train.report --reuse`` reads a row back
    from its summary.json instead of re-running it, and re-runs one of another episode count."""
    from train import evaluate, report

    out = lag_run[0] / "eval_apf"
    eval_args = evaluate.Args(model=str(lag_run[0]), out=str(out), episodes=1, shield_override="apf", video=False)
    row = report._evaluate(False, eval_args)
    assert row["agent"] == "ppo_lag (none-trained, seed 0), cost budget 0" and row["shield"] == "apf"
    ran = []
    monkeypatch.setattr(evaluate, "main", lambda a: ran.append(a.episodes) or row)
    reused = report._evaluate(True, eval_args)
    assert json.dumps({k: reused[k] for k in row}) == json.dumps(row) and not ran  # json: NaN equals NaN
    report._evaluate(True, evaluate.Args(**{**vars(eval_args), "episodes": 2}))
    report._evaluate(False, eval_args)
    assert ran == [2, 1]


def _model(**over):
    args = ppo_lag.Args(**{**TINY, **over})
    env = ppo_lag.ppo.make_env(args)
    return ppo_lag.build_model(env, args), env


def test_multiplier_stays_at_its_clamp_under_budget_and_costs_are_the_envs(tmp_path):
    """A budget no episode can exceed: the first step (0.001 - 0.035) is clamped to 0, and the
    multiplier stays there. The per-step costs the cost GAE saw are the colliding steps the
    safety counter saw."""
    model, env = _model(cost_budget=1e6)
    try:
        counter = SafetyCounter()
        model.learn(ROLLOUT, callback=safety_callback(counter))
        assert model.lagrangian_multiplier == 0.0
        assert counter.collisions > 0 and model._step_costs.sum() == counter.collisions
        model.learn(ROLLOUT, reset_num_timesteps=False)
        assert model.lagrangian_multiplier == 0.0
        model.lagrange.value.data.fill_(0.25)  # the round trip keeps what was saved, not the init
        model.save(tmp_path / "m.zip")
    finally:
        env.close()
    loaded = ppo_lag.PPOLag.load(tmp_path / "m.zip")
    assert loaded.lagrangian_multiplier == 0.25 and loaded.cost_budget == 1e6
    for name, tensor in model.cost_critic.state_dict().items():
        assert th_equal(loaded.cost_critic.state_dict()[name], tensor), name
    assert loaded.lagrange.optimizer.state_dict()["state"][0]["step"] == 2


def th_equal(a, b) -> bool:
    return bool((a == b).all())


def test_cost_gae_by_hand():
    """gamma = lam = 0.5, costs (0, 1, 0), V_c = (0.2, 0.4, 0.1), a new episode at step 2, last
    value 0.3 (not done): delta_2 = 0 + 0.5 * 0.3 - 0.1 = 0.05; delta_1 = 1 - 0.4 = 0.6 (the
    episode ends); A_0 = (0 + 0.5 * 0.4 - 0.2) + 0.25 * 0.6 = 0.15."""
    adv, ret = ppo_lag.gae([[0.0], [1.0], [0.0]], [[0.2], [0.4], [0.1]], [[1.0], [0.0], [1.0]], [0.3], [False],
                           gamma=0.5, lam=0.5)
    np.testing.assert_allclose(adv[:, 0], [0.15, 0.6, 0.05], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [0.35, 1.0, 0.15], rtol=1e-6)
    # the last step done: nothing bootstrapped from last_values
    adv, _ = ppo_lag.gae([[0.0], [1.0], [0.0]], [[0.2], [0.4], [0.1]], [[1.0], [0.0], [1.0]], [0.3], [True],
                         gamma=0.5, lam=0.5)
    assert math.isclose(adv[2, 0], -0.1, rel_tol=1e-6)


def test_cost_gae_is_sb3s_reward_gae():
    """The same recursion as SB3's RolloutBuffer on a random rollout with episode ends."""
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer

    rng = np.random.default_rng(0)
    n, envs = 7, 3
    buf = RolloutBuffer(n, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)), n_envs=envs, gamma=0.9,
                        gae_lambda=0.8)
    costs, values, starts = rng.random((n, envs)), rng.random((n, envs)), rng.random((n, envs)) < 0.3
    for t in range(n):
        buf.add(np.zeros((envs, 2)), np.zeros((envs, 1)), costs[t], starts[t], _t(values[t]), _t(np.zeros(envs)))
    last, dones = rng.random(envs), np.array([True, False, True])
    buf.compute_returns_and_advantage(_t(last), dones)
    adv, ret = ppo_lag.gae(costs, values, starts, last, dones, gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv, buf.advantages, rtol=1e-5)
    np.testing.assert_allclose(ret, buf.returns, rtol=1e-5)


def _t(x):
    import torch

    return torch.as_tensor(x, dtype=torch.float32)


def test_combined_advantage_is_omnisafes():
    adv_r, adv_c = np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 3.0])
    got = ppo_lag.combined_advantage(adv_r, adv_c, 0.5)
    std_r = (adv_r - 2.0) / (np.std(adv_r) + 1e-8)
    np.testing.assert_allclose(got, (std_r - 0.5 * (adv_c - 1.0)) / 1.5, rtol=1e-6)
    np.testing.assert_allclose(ppo_lag.combined_advantage(adv_r, adv_c, 0.0), std_r, rtol=1e-6)


@pytest.mark.parametrize("setting, value, match", [
    ("cost_budget", -1.0, "cost_budget must be a finite number >= 0"),
    ("cost_budget", math.nan, "cost_budget must be a finite number >= 0"),
    ("cost_budget", math.inf, "cost_budget must be a finite number >= 0"),
    ("lambda_lr", 0.0, "lambda_lr must be a finite number > 0"),
    ("lambda_lr", math.nan, "lambda_lr must be a finite number > 0"),
    ("lambda_init", -0.1, "lambda_init must be a finite number >= 0"),
    ("cost_window", 0, "cost_window must be an integer >= 1"),
    ("snapshot_every", -1, "snapshot_every must be an integer >= 0"),
])
def test_bad_lagrange_settings_are_refused(setting, value, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        ppo_lag.main(ppo_lag.Args(**{**TINY, setting: value, "run_dir": str(tmp_path / "never")}))
    assert not (tmp_path / "never").exists()  # refused before anything is built or written


def test_cli_refuses_a_negative_budget(tmp_path):
    import subprocess
    import sys

    bad = subprocess.run([sys.executable, "-m", "train.ppo_lag", "--cost-budget", "-2", "--run-dir", "run"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "cost_budget must be a finite number >= 0, got -2.0" in bad.stderr
    assert not (tmp_path / "run").exists()


def test_on_contact_stop_gives_the_lagrangian_every_contact_of_an_episode(tmp_path):
    """Safety-Gymnasium's convention (``--on-contact stop``, no penalty): a contact ends nothing, so
    an episode's cost is its number of contact steps, and the multiplier's J_c sees more than the
    0-or-1 of the default; the run records the mode in its env kwargs."""
    run_dir = tmp_path / "stop"
    args = ppo_lag.Args(**{**TINY, "on_contact": "stop", "collision_penalty": 0.0, "max_cycles": 120,
                           "cost_budget": 25.0, "total_timesteps": ROLLOUT, "run_dir": str(run_dir)})
    summary = ppo_lag.main(args)
    rows = _rows(run_dir)
    assert summary["episodes"] >= 4 and float(rows[0]["lagrange/ep_cost_mean"]) > 1.0, (summary, rows[0])
    record = json.loads((run_dir / "args.json").read_text())
    assert record["env_kwargs"]["on_contact"] == "stop" and record["env_kwargs"]["collision_penalty"] == 0.0
    assert record["args"]["cost_budget"] == 25.0


def _pid_reference(costs, budget, init=0.001, kp=0.1, ki=0.01, kd=0.01, d_delay=10, a_p=0.95, a_d=0.95):
    """Stooke et al. 2020, Algorithm 2, written out with a deque: lambda after each J_c in costs."""
    from collections import deque

    i_term, p_term, c_avg, past, out = init, 0.0, 0.0, deque([0.0], maxlen=d_delay), []
    for j in costs:
        e = j - budget
        i_term = max(0.0, i_term + ki * e)
        p_term = a_p * p_term + (1 - a_p) * e
        c_avg = a_d * c_avg + (1 - a_d) * j
        out.append(max(0.0, kp * p_term + i_term + kd * max(0.0, c_avg - past[0])))
        past.append(c_avg)
    return out


def test_pid_multiplier_is_stooke_algorithm_2():
    """Over 40 rollouts of a cost that rises, falls and rises again (past the derivative's 3-rollout
    delay), the multiplier equals the written-out algorithm, with its clamp at 0 and its derivative
    term both exercised."""
    costs = [30.0 * np.sin(k / 6.0) ** 2 + k / 4.0 for k in range(40)]
    gains = ppo_lag.PIDGains(kp=0.3, ki=0.05, kd=0.2, d_delay=3)
    pid = ppo_lag.PIDMultiplier(0.001, gains)
    got = []
    for j in costs:
        pid.update(j, 10.0)
        got.append(float(pid.value))
    ref = _pid_reference(costs, 10.0, kp=0.3, ki=0.05, kd=0.2, d_delay=3)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    assert got[0] == 0.0 and max(got) > 20.0  # the clamp at 0 under budget, then the rise over it
    no_d = _pid_reference(costs, 10.0, kp=0.3, ki=0.05, kd=0.0, d_delay=3)
    assert np.max(np.abs(np.asarray(got) - no_d)) > 0.5  # the derivative term took part


def test_a_pid_run_logs_saves_and_reloads_its_multiplier(tmp_path):
    """``--multiplier pid``: two rollouts at budget 0 on the colliding untrained policy; each logged
    multiplier is the algorithm's on the logged episode costs; the run records algo ppo_pid_lag; the
    saved model keeps the controller's state (its next update equals the unsaved one's)."""
    run_dir = tmp_path / "pid"
    summary = ppo_lag.main(ppo_lag.Args(**{**TINY, "multiplier": "pid", "total_timesteps": 2 * ROLLOUT,
                                           "run_dir": str(run_dir)}))
    rows = _rows(run_dir)
    assert len(rows) == 2 and summary["collisions"] > 0
    costs = [float(r["lagrange/ep_cost_mean"]) for r in rows]
    np.testing.assert_allclose([float(r["lagrange/multiplier"]) for r in rows], _pid_reference(costs, 0.0),
                               rtol=1e-6)
    assert json.loads((run_dir / "args.json").read_text())["algo"] == "ppo_pid_lag"
    model = ppo_lag.PPOLag.load(run_dir / "model.zip")
    assert model.pid == ppo_lag.PIDGains() and isinstance(model.lagrange, ppo_lag.PIDMultiplier)
    assert math.isclose(model.lagrangian_multiplier, float(rows[-1]["lagrange/multiplier"]), rel_tol=1e-6)
    model.lagrange.update(3.0, 0.0)
    np.testing.assert_allclose(model.lagrangian_multiplier, _pid_reference(costs + [3.0], 0.0)[-1], rtol=1e-6)


@pytest.mark.parametrize("setting, value, match", [
    ("multiplier", "adam", "multiplier must be one of"), ("pid_kp", -0.1, "pid_kp must be a finite number >= 0"),
    ("pid_ki", math.nan, "pid_ki must be"), ("pid_d_delay", 0, "pid_d_delay must be an integer >= 1"),
    ("pid_alpha_p", 1.0, r"pid_alpha_p must be a number in \[0, 1\)")])
def test_bad_pid_settings_are_refused(setting, value, match, tmp_path):
    over = {"multiplier": "pid", setting: value} if setting != "multiplier" else {setting: value}
    with pytest.raises(ValueError, match=match):
        ppo_lag.main(ppo_lag.Args(**{**TINY, **over, "run_dir": str(tmp_path / "never")}))


def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    """A run checkpointed every rollout, killed in its third (its last checkpoint: the start of the
    third; what only a finished run writes removed), then the same command with --resume and a
    larger target: it goes on from the checkpoint (the third rollout done again, logged once), the
    multiplier's climb continues where it was (0.001 + 0.035 k, k = 1..4), the safety counter and the
    log carry over (``read_progress`` joins the parts), and a resume with other arguments is refused."""
    from train.common import read_progress

    run_dir = tmp_path / "resume"
    base = {**TINY, "run_dir": str(run_dir), "checkpoint_every": ROLLOUT, "cost_budget": 0.0}
    ppo_lag.main(ppo_lag.Args(**base, total_timesteps=3 * ROLLOUT))
    assert json.loads((run_dir / "checkpoint" / "state.json").read_text())["num_timesteps"] == 2 * ROLLOUT
    for name in ("model.zip", "safety.json", "args.json"):
        (run_dir / name).unlink()
    with pytest.raises(ValueError, match=r"learning_rate: 0\.0003, now 0\.001"):
        ppo_lag.main(ppo_lag.Args(**base, total_timesteps=4 * ROLLOUT, resume=True, learning_rate=1e-3))
    summary = ppo_lag.main(ppo_lag.Args(**base, total_timesteps=4 * ROLLOUT, resume=True))
    rows = read_progress(run_dir)
    assert (run_dir / "progress.part0.csv").is_file() and len(rows) == 4
    for k, row in enumerate(rows, start=1):
        assert math.isclose(float(row["lagrange/multiplier"]), 0.001 + 0.035 * k, rel_tol=1e-5), (k, row)
    assert summary["total_timesteps"] == summary["steps"] == 4 * ROLLOUT
    assert ppo_lag.PPOLag.load(run_dir / "model.zip").num_timesteps == 4 * ROLLOUT
