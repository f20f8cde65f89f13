"""``train/rllib.py`` end to end on a local Ray with tiny budgets: the safety counter on the env runners,
checkpoints, a killed run resumed, the bad inputs, and ``agents.RLlibAgent`` through ``train.evaluate``.
One Ray session (2 CPUs) serves every test of the module that needs one."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("ray.rllib")

from agents import RLlibAgent, load_agent  # noqa: E402
from agents.rllib import COMPLETE_MARK, complete_checkpoints  # noqa: E402
from apf_envs._optional import MissingExtraError  # noqa: E402
from train import evaluate, rllib  # noqa: E402
from train.common import SafetyCounter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SB3_SAFETY_KEYS = {"steps", "collisions", "overlaps", "mount_contacts", "saturated", "fallbacks", "unguarded",
                   "min_exact_clearance", "shield_active_fraction", "episodes", "successes", "total_timesteps",
                   "wall_s"}
# 2 iterations of 256 env steps (2 envs of 100 steps: some episodes end in each), one epoch of 2 minibatches
TINY = dict(total_timesteps=512, train_batch_size=256, minibatch_size=256, num_epochs=1, num_envs_per_env_runner=2,
            max_cycles=100, checkpoint_every=1)
TINY_FLAGS = ["--total-timesteps", "512", "--train-batch-size", "256", "--minibatch-size", "256", "--num-epochs", "1",
              "--num-envs-per-env-runner", "2", "--max-cycles", "100"]


def _progress(run_dir: Path) -> list[dict]:
    with open(run_dir / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def _snapshot(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ray_session():
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def tiny_run(ray_session, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rllib") / "run"
    summary = rllib.main(rllib.Args(run_dir=str(run_dir), **TINY))
    return run_dir, summary


def test_tiny_shielded_run_counts_every_env_step_and_no_collision(tiny_run):
    run_dir, summary = tiny_run
    assert {"args.json", "safety.json", "progress.csv", "checkpoints", "rl_module"} <= {p.name for p in
                                                                                      run_dir.iterdir()}
    saved = json.loads((run_dir / "safety.json").read_text())
    assert saved == summary and set(saved) == SB3_SAFETY_KEYS  # the SB3 scripts' safety.json
    assert summary["collisions"] == summary["overlaps"] == 0 and summary["min_exact_clearance"] > 0
    assert summary["shield_active_fraction"] > 0 and summary["episodes"] >= 4  # the shield acted; episodes ended
    rows = _progress(run_dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    # the counter saw exactly the env steps RLlib sampled, each one step of both arms
    assert summary["steps"] == summary["total_timesteps"] == sum(int(float(r["rllib_env_steps_sampled"])) for r in rows)
    assert 512 <= summary["steps"] < 512 + 2 * 2  # the budget, overshot by less than a vector step per iteration
    assert sum(int(float(r["rllib_agent_steps_sampled"])) for r in rows) == 2 * summary["steps"]
    assert int(rows[-1]["env_steps"]) == summary["steps"] and sum(int(r["episodes"]) for r in rows) == summary[
        "episodes"]
    record = json.loads((run_dir / "args.json").read_text())
    assert record["framework"] == "rllib" and record["form"] == "shared" and record["env_kwargs"]["task"] == "crossing"
    assert [p.name for p in complete_checkpoints(run_dir / "checkpoints")] == ["checkpoint_000001",
                                                                               "checkpoint_000002"]


def test_rllib_agent_evaluates_through_train_evaluate(tiny_run, tmp_path, monkeypatch):
    run_dir, _ = tiny_run
    monkeypatch.chdir(run_dir.parent)
    agent = load_agent(run_dir.name)  # a relative path, as on the command line
    assert isinstance(agent, RLlibAgent) and agent.form == "shared" and list(agent.modules) == ["shared"]
    row = evaluate.main(evaluate.Args(model=str(run_dir), episodes=1, out=str(tmp_path), video=False))
    assert row["agent"] == "rllib_ppo (apf-trained, seed 0), return-scaled rewards" and row["collision_steps"] == 0
    again = evaluate.main(evaluate.Args(model=str(run_dir / "checkpoints" / "checkpoint_000002"), episodes=1,
                                        out=str(tmp_path / "ckpt"), video=False))
    assert again["mean_return"] == row["mean_return"]  # deterministic; the export is the last checkpoint's modules
    env = gym.make("apf_envs/PlanarArms-v0", **agent.env_kwargs)
    obs, _ = env.reset(seed=3)
    action = agent.action(obs, env.unwrapped)
    assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1)
    np.testing.assert_array_equal(action, agent.action(obs, env.unwrapped))


def test_per_arm_policy_on_a_remote_env_runner(ray_session, tmp_path):
    """One module per arm, sampled by a remote env runner (an actor), whose counts reach the driver's
    totals. (Two runners' counts add as RLlib's metrics add them; an actor costs seconds to start.)"""
    summary = rllib.main(rllib.Args(run_dir=str(tmp_path), policy="per-arm", num_env_runners=1,
                                    **{**TINY, "total_timesteps": 256}))
    rows = _progress(tmp_path)
    assert len(rows) == 1 and summary["steps"] == int(float(rows[0]["rllib_env_steps_sampled"])) >= 256
    agent = RLlibAgent(tmp_path)
    assert agent.form == "per-arm" and sorted(agent.modules) == ["arm_0", "arm_1"]
    state = [m.state_dict() for m in agent.modules.values()]
    assert any(not np.allclose(state[0][k].numpy(), state[1][k].numpy()) for k in state[0])  # two policies


def test_a_killed_run_resumes_from_its_last_checkpoint(ray_session, tmp_path, monkeypatch):
    """Kill a run (SIGKILL) once its first checkpoint is complete, resume it by a relative path (as the
    README's command does): the iterations continue after the checkpoint (at most checkpoint_every
    lost), the totals are the sums of the iterations'."""
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    flags = [*TINY_FLAGS, "--total-timesteps", "1536", "--checkpoint-every", "2", "--num-cpus", "1"]
    proc = subprocess.Popen([sys.executable, "-m", "train.rllib", "--run-dir", str(run_dir), *flags], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 240
    try:
        while not complete_checkpoints(run_dir / "checkpoints"):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint within 240 s"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its Ray workers
        proc.wait()
    killed_rows = len(_progress(run_dir))
    assert 2 <= killed_rows < 6  # the kill came before the end
    ckpt_iteration = json.loads((complete_checkpoints(run_dir / "checkpoints")[-1] / COMPLETE_MARK).read_text())[
        "iteration"]
    assert killed_rows - ckpt_iteration <= 2
    monkeypatch.chdir(tmp_path)
    summary = rllib.main(rllib.Args(resume="run", total_timesteps=1))  # the saved arguments win
    rows = _progress(run_dir)
    assert [int(r["iteration"]) for r in rows] == list(range(1, 7))  # none twice, none missing
    assert summary["steps"] == sum(int(float(r["rllib_env_steps_sampled"])) for r in rows) >= 1536
    assert summary["episodes"] == sum(int(r["episodes"]) for r in rows)
    assert summary["collisions"] == sum(int(r["collisions"]) for r in rows) == int(rows[-1]["total_collisions"])
    assert math.isclose(summary["min_exact_clearance"], min(float(r["min_exact_clearance"]) for r in rows))


def test_safety_counts_merge_as_one_counter():
    infos = [{"cost": 0.0, "exact_clearance": 0.2, "success": False}, {"cost": 1.0, "exact_clearance": -0.01},
             {"cost": 0.0, "exact_clearance": 0.05, "success": True}]
    whole, a, b = SafetyCounter(), SafetyCounter(), SafetyCounter()
    whole.update(infos, [False, False, True])
    a.update(infos[:1], [False])
    b.update(infos[1:], [False, True])
    merged = SafetyCounter()
    merged.merge(a.counts())
    merged.merge(b.counts())
    assert merged.summary() == whole.summary() and json.loads(json.dumps(merged.counts())) == merged.counts()


def test_env_info_folds_the_arms_as_the_gymnasium_env():
    arms = {"arm_0": {"cost": 0.0, "exact_clearance": 0.1, "success": True, "shield_active": False},
            "arm_1": {"cost": 1.0, "exact_clearance": -0.2, "success": False, "shield_active": True}}
    assert rllib.env_info(arms) == {"cost": 1.0, "exact_clearance": -0.2, "success": False, "shield_active": True}


def test_bad_inputs_get_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        rllib.cli(["--no-such-option", "3"])
    assert exc.value.code != 0 and "no-such-option" in capsys.readouterr().err
    with pytest.raises(rllib.RLlibError, match=r"cannot reach a Ray cluster at 127\.0\.0\.1:9 .*ray start --head"):
        rllib.init_ray(rllib.Args(address="127.0.0.1:9", connect_timeout_s=1.0))
    with pytest.raises(ValueError, match="HOST:PORT"):
        rllib.main(rllib.Args(address="localhost"))
    with pytest.raises(ValueError, match="checkpoint-every"):
        rllib.main(rllib.Args(checkpoint_every=0))
    with pytest.raises(SystemExit) as exc:  # the command line prints the error, no traceback
        rllib.cli(["--resume", str(tmp_path / "nothing")])
    assert exc.value.code == 2 and "no such directory" in capsys.readouterr().err


def test_a_failed_resume_leaves_the_run_dir_as_it_was(tiny_run, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], run_dir)
    (run_dir / "args.json").write_text("{not json")
    before = _snapshot(run_dir)
    with pytest.raises(rllib.RLlibError, match="args.json is missing or not"):
        rllib.main(rllib.Args(resume=str(run_dir)))
    assert _snapshot(run_dir) == before
    shutil.copy(tiny_run[0] / "args.json", run_dir / "args.json")
    last, first = complete_checkpoints(run_dir / "checkpoints")[::-1]
    (last / COMPLETE_MARK).write_text("garbage")
    before = _snapshot(run_dir)
    with pytest.raises(rllib.RLlibError, match="checkpoint_000002.*corrupted"):
        rllib.main(rllib.Args(resume=str(run_dir)))
    assert _snapshot(run_dir) == before
    shutil.rmtree(run_dir / "checkpoints")
    with pytest.raises(rllib.RLlibError, match="no complete checkpoint"):
        rllib.main(rllib.Args(resume=str(run_dir)))
    with pytest.raises(rllib.RLlibError, match="already holds a run"):  # and a new run would not overwrite it
        rllib.main(rllib.Args(run_dir=str(run_dir), **TINY))


def test_a_corrupted_checkpoint_is_reported_not_restored(tiny_run, ray_session, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], run_dir)
    last = complete_checkpoints(run_dir / "checkpoints")[-1]
    for p in (last / "learner_group").rglob("*.pkl"):
        p.write_bytes(b"not a pickle")
    before = _snapshot(run_dir)
    with pytest.raises(rllib.RLlibError, match="checkpoint_000002 is corrupted or incomplete"):
        rllib.main(rllib.Args(resume=str(run_dir)))
    assert _snapshot(run_dir) == before


def test_a_missing_rllib_extra_names_the_extra(monkeypatch):
    for name in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(MissingExtraError, match=r"apf-envs\[rllib\]"):
        rllib.main(rllib.Args())
    with pytest.raises(MissingExtraError, match=r"apf-envs\[rllib\]"):
        RLlibAgent("anything")


def test_args_round_trip_through_args_json(tiny_run):
    record = json.loads((tiny_run[0] / "args.json").read_text())
    resumed, *_ = rllib.load_resume(rllib.Args(resume=str(tiny_run[0])))
    assert dataclasses.asdict(resumed) == {**record["args"], "resume": None, "run_dir": str(tiny_run[0]),
                                           "hiddens": tuple(record["args"]["hiddens"])}


def test_report_appends_an_rllib_run_to_the_table(tiny_run, tmp_path):
    """``train.report --append``: the run's rows at the end of both tables (before the across-seeds
    section, rebuilt last), every other row kept in order."""
    import shutil

    from train import report

    shutil.copy(ROOT / "results" / "table.md", tmp_path / "table.md")
    shutil.copytree(tiny_run[0], tmp_path / "rllib_tiny", ignore=shutil.ignore_patterns("eval*", "checkpoints"))
    before = (tmp_path / "table.md").read_text()
    text = report.main(report.Args(results=str(tmp_path), episodes=1, video=False,
                                   append=(str(tmp_path / "rllib_tiny"),)))
    assert (tmp_path / "table.md").read_text() == text
    # the across-seeds section is rebuilt from the runs in --results: here one run, so no section
    assert report.SEEDS_HEADING in before and report.SEEDS_HEADING not in text
    before = before.split(report.SEEDS_HEADING)[0]
    head, tail = text.split(report.TRAIN_HEADING)
    old_head, old_tail = before.split(report.TRAIN_HEADING)
    assert head.startswith(old_head)
    assert head[len(old_head):].startswith("| rllib_ppo (apf-trained, seed 0), return-scaled rewards | apf | 1 |")
    assert tail.startswith(old_tail) and tail[len(old_tail):].startswith("| rllib_tiny | rllib_ppo | apf | ")
    with pytest.raises(ValueError, match="already in"):
        report.main(report.Args(results=str(tmp_path), episodes=1, video=False, append=(str(tmp_path / "rllib_tiny"),)))


def test_export_writes_a_checkpoints_results_without_ray(tiny_run, tmp_path, monkeypatch):
    """``--resume RUN --export``: safety.json and rl_module/ of the last complete checkpoint (a stopped run)."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], run_dir)
    (run_dir / "safety.json").unlink()
    shutil.rmtree(run_dir / "rl_module")
    shutil.rmtree(complete_checkpoints(run_dir / "checkpoints")[-1])  # stopped after its first checkpoint
    with pytest.raises(ValueError, match="--export needs --resume"):
        rllib.main(rllib.Args(export=True))
    monkeypatch.setattr(rllib, "init_ray", None)  # no Ray
    summary = rllib.main(rllib.Args(resume=str(run_dir), export=True))
    rows = _progress(run_dir)
    assert summary == json.loads((run_dir / "safety.json").read_text())
    assert summary["steps"] == int(rows[0]["env_steps"]) < tiny_run[1]["steps"]  # the first iteration's
    assert RLlibAgent(run_dir).form == "shared"


def test_a_cluster_token_at_hand_turns_token_auth_on(tmp_path):
    environ = {}
    assert not rllib.use_cluster_token(environ, home=tmp_path) and environ == {}
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text("t" * 32)
    assert rllib.use_cluster_token(environ, home=tmp_path) and environ == {"RAY_AUTH_MODE": "token"}
    environ = {"RAY_AUTH_MODE": "disabled"}  # set by the user: left alone
    assert not rllib.use_cluster_token(environ, home=tmp_path) and environ == {"RAY_AUTH_MODE": "disabled"}
    environ = {"RAY_AUTH_TOKEN": "t" * 32}
    assert rllib.use_cluster_token(environ, home=tmp_path / "nowhere") and environ["RAY_AUTH_MODE"] == "token"


def test_return_scaling_is_sb3s_vecnormalize():
    """``train.rllib.ReturnScaled`` on the PettingZoo env against SB3's ``RunningMeanStd`` fed the
    same returns (both agents' discounted returns per step, reset at the episode's end): the same
    scaled rewards over 150 steps of an episode that ends and restarts, and raw rewards scaled to
    order 1 (the raw ones are order 1e0 to 1e2)."""
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    from apf_envs import planar_arms_v0
    from train.rllib import ReturnScaled

    kwargs = dict(task="random", max_cycles=60, arm_termination="together")
    raw, scaled = planar_arms_v0.parallel_env(**kwargs), ReturnScaled(planar_arms_v0.parallel_env(**kwargs), 0.99)
    rms, returns = RunningMeanStd(shape=()), {}
    rng = np.random.default_rng(0)
    raw.reset(seed=4)
    scaled.reset(seed=4)
    for _ in range(150):
        if not raw.agents:
            raw.reset(seed=5)
            scaled.reset(seed=5)
        actions = {a: rng.uniform(-1, 1, raw.action_space(a).shape).astype(np.float32) for a in raw.agents}
        _, r_raw, term, trunc, _ = raw.step(actions)
        _, r_scaled, _, _, _ = scaled.step(actions)
        agents = list(r_raw)
        ret = np.array([0.99 * returns.get(a, 0.0) + r_raw[a] for a in agents])
        rms.update(ret)
        for a, R in zip(agents, ret):
            expect = float(np.clip(r_raw[a] / np.sqrt(rms.var + 1e-8), -10.0, 10.0))
            assert r_scaled[a] == pytest.approx(expect, rel=1e-9, abs=1e-12)
            returns[a] = 0.0 if (term[a] or trunc[a]) else R
    assert abs(r_raw[agents[0]]) > 2.0 * abs(r_scaled[agents[0]])
