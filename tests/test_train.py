"""The training scripts end to end with tiny budgets, the safety counter, evaluation and
``agents.SB3Agent``; the committed trained models reproduce their committed evaluations."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents import SB3Agent  # noqa: E402
from apf_envs import planar_arms_v0  # noqa: E402
from apf_envs.envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from train import evaluate, ppo, ppo_shared, sac  # noqa: E402
from train.common import SafetyCounter, TaskArgs  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "results"
TINY = dict(progress_bar=False, tensorboard=True)


def _files(run_dir: Path) -> set[str]:
    return {p.name for p in run_dir.iterdir()}


def _check_run(run_dir: Path, summary: dict, algo: str):
    names = _files(run_dir)
    assert {"model.zip", "args.json", "safety.json", "progress.csv"} <= names
    assert any(n.startswith("events.out.tfevents") for n in names)
    record = json.loads((run_dir / "args.json").read_text())
    assert record["algo"] == algo and record["env_kwargs"]["task"] == "crossing"
    assert json.loads((run_dir / "safety.json").read_text()) == summary
    with open(run_dir / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and "safety/collisions" in rows[-1]


def test_ppo_tiny_budget_shielded_reports_no_collision(tmp_path):
    args = ppo.Args(total_timesteps=512, num_envs=2, n_steps=128, batch_size=64, n_epochs=1,
                    run_dir=str(tmp_path), **{**TINY, "progress_bar": True})
    summary = ppo.main(args)
    _check_run(tmp_path, summary, "ppo")
    assert summary["steps"] == summary["total_timesteps"] == 512
    assert summary["collisions"] == summary["overlaps"] == 0 and summary["min_exact_clearance"] > 0
    assert summary["shield_active_fraction"] > 0  # the shield acted; nothing got through


def test_ppo_shared_tiny_budget_shielded_reports_no_collision(tmp_path):
    args = ppo_shared.Args(total_timesteps=512, num_envs=2, n_steps=64, batch_size=64, n_epochs=1,
                           run_dir=str(tmp_path), shield="spheres", **TINY)
    summary = ppo_shared.main(args)
    _check_run(tmp_path, summary, "ppo_shared")
    assert summary["steps"] == 512  # arm steps: 2 envs x 2 arms x 64 x 2 rollouts
    assert summary["collisions"] == summary["overlaps"] == 0 and summary["min_exact_clearance"] > 0


def test_sac_tiny_budget_shielded_reports_no_collision(tmp_path):
    args = sac.Args(total_timesteps=400, num_envs=2, learning_starts=100, batch_size=32, net_arch=(32, 32),
                    max_cycles=25,
                    run_dir=str(tmp_path), **TINY)
    summary = sac.main(args)
    _check_run(tmp_path, summary, "sac")
    assert summary["collisions"] == summary["overlaps"] == 0


def test_unshielded_training_counts_its_collisions(tmp_path):
    """Without a shield the untrained policy (the PD law plus noise) drives the arms into each
    other and the wall: the counter must see it, and agree with the episodes' own ends."""
    args = ppo.Args(shield="none", total_timesteps=1024, num_envs=4, n_steps=128, batch_size=128, n_epochs=1,
                    run_dir=str(tmp_path), **TINY)
    summary = ppo.main(args)
    assert summary["collisions"] > 0 and summary["overlaps"] > 0 and summary["min_exact_clearance"] < 0
    assert summary["shield_active_fraction"] == 0
    # every episode ended at a collision (none reaches its goals in 256 steps): the counter
    # saw each final step's cost, which is what ends it
    assert summary["episodes"] > 0 and summary["collisions"] >= summary["episodes"]


def test_safety_counter_counts_each_kind():
    c = SafetyCounter()
    c.update([{"cost": 0.0, "exact_clearance": 0.2, "shield_active": True},
              {"cost": 1.0, "exact_clearance": -0.01, "shield_active": False, "success": False}], dones=[False, True])
    c.update([{"cost": 1.0, "exact_clearance": 0.003}, {"cost": 0.0, "success": True}], dones=[False, True])
    s = c.summary()
    assert (s["steps"], s["collisions"], s["overlaps"], s["episodes"], s["successes"]) == (4, 2, 1, 2, 1)
    assert s["min_exact_clearance"] == -0.01 and s["shield_active_fraction"] == 0.25
    assert list(c.recent) == [False, True] and s["mount_contacts"] == 0
    c.update([{"cost": 1.0, "exact_clearance": -0.002, "mount_clearance": -0.002}])  # a first link on its mount
    assert (c.summary()["mount_contacts"], c.summary()["collisions"]) == (1, 3)


def test_task_args_take_the_8x6_cell_with_two_people_and_evaluate_counts_passive_contacts(tmp_path):
    """``--scene arms8x6`` drops --base-separation (the cell's bases are its own); the evaluation labels the
    row with the scene and counts the steps of a body walking into stopped arms apart."""
    from train import evaluate

    kw = TaskArgs(scene="arms8x6", bodies="two_people", limits=True, governor="braking").env_kwargs()
    assert kw["scene"] == "arms8x6" and "base_separation" not in kw and kw["bodies"] == "two_people"
    assert TaskArgs().env_kwargs()["base_separation"] == 2.5
    args = evaluate.Args(model="pd", scene="arms8x6", bodies="two_people", limits=True, governor="braking",
                         episodes=1, max_cycles=20, out=str(tmp_path), video=False)
    row = evaluate.main(args)
    assert row["agent"].endswith("bodies two_people, scene arms8x6") and row["passive_contact_steps"] >= 0
    assert json.loads((tmp_path / "summary.json").read_text())["env_kwargs"]["scene"] == "arms8x6"


def test_task_args_refuse_an_unknown_shield():
    with pytest.raises(ValueError, match="shield must be one of"):
        TaskArgs(shield="walls").env_kwargs()


# -- the parameter-sharing VecEnv ------------------------------------------------------------
def _shared(n=2, **kw):
    return SharedPolicyVecEnv([planar_arms_v0.parallel_env(**{**TaskArgs().env_kwargs(), **kw}) for _ in range(n)])


def test_shared_vec_env_keeps_the_final_step_info_of_a_collision():
    venv = _shared(shield=None)
    venv.seed(3)
    obs = venv.reset()
    assert obs.shape == (4, venv.observation_space.shape[0])
    for _ in range(300):
        obs, rewards, dones, infos = venv.step(np.zeros((4, 4), np.float32))
        if dones.any():
            break
    k = int(np.flatnonzero(dones)[0]) // 2
    ended = infos[2 * k:2 * k + 2]
    assert dones[2 * k] and dones[2 * k + 1]  # both arms end together
    assert max(i["cost"] for i in ended) == 1.0 and all("terminal_observation" in i for i in ended)
    assert venv.reset_infos[2 * k]["cost"] == 0.0 and venv.reset_infos[2 * k]["t"] == 0.0
    venv.close()


def test_shared_vec_env_seeding_and_errors():
    a, b = _shared(), _shared()
    a.seed(5)
    b.seed(5)
    np.testing.assert_array_equal(a.reset(), b.reset())
    with pytest.raises(RuntimeError, match="arm_termination='together'"):
        venv = _shared(shield=None, arm_termination="each")
        venv.seed(0)
        venv.reset()
        for _ in range(300):
            venv.step(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="one observation and action space"):
        from apf_envs import Arm, Obstacle, Scene

        arms = (Arm(base=(-1, 0.5), lengths=(1.0, 0.5), widths=(0.1, 0.1), masses=(1.0, 1.0)),
                Arm(base=(1, 0.5), lengths=(1.0, 0.5, 0.5), widths=(0.1,) * 3, masses=(1.0,) * 3))
        scene = Scene(arms=arms, obstacles=(Obstacle(center=(0, 0), angle=0, length=6, width=0.05),),
                      rho=0.25, eps=0.02, delta=8.0)
        SharedPolicyVecEnv([planar_arms_v0.parallel_env(scene=scene, task="random", control="torque")])


# -- evaluation and SB3Agent -----------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    ppo.main(ppo.Args(total_timesteps=256, num_envs=2, n_steps=128, batch_size=64, n_epochs=1,
                      run_dir=str(run_dir), progress_bar=False, tensorboard=False))
    return run_dir


def test_a_governed_run_is_deployed_under_another_governor(tiny_run, tmp_path):
    """``governor_override``: a run trained with limits under the one-brake governor, evaluated under
    the split-travel one (its label says so, and its episodes run governed: the blend shows); a run
    trained without limits is refused, naming the override."""
    run_dir = tmp_path / "governed"
    ppo.main(ppo.Args(total_timesteps=128, num_envs=2, n_steps=64, batch_size=64, n_epochs=1, limits=True,
                      governor="braking", max_cycles=20, run_dir=str(run_dir), progress_bar=False,
                      tensorboard=False))
    row = evaluate.main(evaluate.Args(model=str(run_dir), episodes=1, out=str(tmp_path / "split"), video=False,
                                      governor_override="braking_split"))
    assert row["agent"].endswith("limits, split-travel braking governor, deployed under it"), row["agent"]
    assert row["blended_fraction"] > 0
    with pytest.raises(ValueError, match="governor_override='braking_split' needs a model trained with limits"):
        evaluate.main(evaluate.Args(model=str(tiny_run), episodes=1, out=str(tmp_path / "no"), video=False,
                                    governor_override="braking_split"))


def test_evaluation_reproduces_its_numbers_for_a_fixed_seed(tiny_run, tmp_path):
    rows = []
    for k in range(2):
        row = evaluate.main(evaluate.Args(model=str(tiny_run), episodes=2, seed=7, out=str(tmp_path / str(k)),
                                          video=k == 0))
        rows.append((row, (tmp_path / str(k) / "episodes.csv").read_text()))
    assert rows[0] == rows[1]
    assert (tmp_path / "0" / "video.mp4").stat().st_size > 1000
    summary = json.loads((tmp_path / "0" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["collision_steps"] == 0 and summary["seed"] == 7


def test_sb3_agent_acts_as_the_saved_policy(tiny_run):
    import gymnasium as gym

    agent = SB3Agent(tiny_run)
    env = gym.make("apf_envs/PlanarArms-v0", **agent.env_kwargs)
    obs, _ = env.reset(seed=0)
    expected, _ = agent.model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(agent.action(obs, env.unwrapped), expected)
    with pytest.raises(ValueError, match="not a run of train/"):
        SB3Agent(tiny_run / "eval_missing")


def test_pd_evaluation_is_the_pd_law_under_the_shield(tmp_path):
    row = evaluate.main(evaluate.Args(model="pd", episodes=3, out=str(tmp_path), video=False))
    with open(tmp_path / "episodes.csv") as f:
        eps = list(csv.DictReader(f))
    assert [int(e["seed"]) for e in eps] == [10_000, 10_001, 10_002]
    assert row["collision_steps"] == 0 and row["shield_active_fraction"] > 0
    assert row["success_rate"] == np.mean([e["success"] == "True" for e in eps])


# every committed run train.evaluate can load (a BenchMARL run has no eval/: its policy is BenchMARL's own)
COMMITTED = sorted(p.parent.name for p in RESULTS.glob("*/args.json")
                   if not json.loads(p.read_text())["algo"].startswith("benchmarl"))


def test_results_are_committed():
    assert {"ppo_apf", "ppo_none"} <= set(COMMITTED)


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_models_reproduce_their_committed_episodes(name, tmp_path):
    """The first episodes of the committed evaluation, rerun from the committed model."""
    committed = RESULTS / name / "eval"
    summary = json.loads((committed / "summary.json").read_text())
    evaluate.main(evaluate.Args(model=str(RESULTS / name), episodes=4, seed=summary["seed"], out=str(tmp_path),
                                video=False))
    with open(committed / "episodes.csv") as f:
        expected = list(csv.DictReader(f))[:4]
    with open(tmp_path / "episodes.csv") as f:
        got = list(csv.DictReader(f))
    for e, g in zip(expected, got):
        assert e["success"] == g["success"] and e["steps"] == g["steps"], (e, g)
        for key in ("return", "min_exact_clearance_m"):
            assert math.isclose(float(e[key]), float(g[key]), rel_tol=1e-6, abs_tol=1e-9), (key, e, g)


def test_report_evaluates_every_run_and_the_baselines(tiny_run, tmp_path):
    import shutil

    from train import report

    shutil.copytree(tiny_run, tmp_path / "ppo_tiny", ignore=shutil.ignore_patterns("eval*"))
    text = report.main(report.Args(results=str(tmp_path), episodes=1, separations=(2.5, 3.0), video=False))
    assert (tmp_path / "table.md").read_text() == text
    for name in ("pd_apf/eval", "pd_none/eval", "pd_sweep/sep3_apf", "ppo_tiny/eval"):
        assert (tmp_path / name / "summary.json").is_file(), name
    assert "| PD + APF | apf | 1 |" in text and "| ppo (apf-trained, seed 0) |" in text
    assert "| ppo_tiny | ppo | apf | 256 |" in text


def test_scripts_run_as_modules_from_any_folder(tmp_path):
    """``python -m train.<name>`` from outside the repository (the installed package), with
    tyro's command line."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "train.ppo_shared", "--total-timesteps", "128", "--num-envs", "1",
                          "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--run-dir", "run",
                          "--no-progress-bar", "--no-tensorboard", "--shield", "none"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads((tmp_path / "run" / "args.json").read_text())["env_kwargs"]["shield"] is None
    bad = subprocess.run([sys.executable, "-m", "train.ppo", "--shield", "walls"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "walls" in bad.stderr + bad.stdout
