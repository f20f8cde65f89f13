"""The envs in the multi-agent and constrained-RL ecosystems: what they need from the env
(numeric infos with the same keys at reset as at step, the declared safety constraint), and
TorchRL's ``check_env_specs``, a tiny BenchMARL run, skrl's and Tianshou's PettingZoo
wrappers. Every package here is in the ``marl`` extra, part of ``dev``: nothing is skipped."""

import json
import math
import os
import sys
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from apf_envs import planar_arms_v0  # noqa: E402
from apf_envs.envs import PlanarArmsVectorEnv  # noqa: E402

# shields, tasks, controls and limits: every info key some setting adds
SETTINGS = [{}, {"task": "random", "control": "torque"}, {"task": "crossing", "shield": None},
            {"limits": True, "shield": "spheres"}, {"shield": "cbf", "control": "torque", "limits": True},
            {"exact_audit": False}, {"limits": True, "governor": "braking", "task": "random"}]
NUMERIC = (int, float, bool)


def _layout(info: dict) -> dict:
    """key -> type of every value (nested dicts recursively)."""
    return {k: _layout(v) if isinstance(v, dict) else type(v) for k, v in info.items()}


def _zero(env, agent):
    return np.zeros(env.action_space(agent).shape, np.float32)


# -- what the ecosystems need from the env ------------------------------------------------------
@pytest.mark.parametrize("kwargs", SETTINGS, ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()) or "default")
def test_reset_and_step_infos_have_the_same_numeric_keys(kwargs):
    par = planar_arms_v0.parallel_env(**kwargs)
    _, reset = par.reset(seed=0)
    _, _, _, _, step = par.step({a: _zero(par, a) for a in par.agents})
    for agent in par.possible_agents:
        assert list(reset[agent]) == list(step[agent]), agent  # same keys, same order
        assert _layout(reset[agent]) == _layout(step[agent])
        assert all(isinstance(v, NUMERIC) for v in step[agent].values()), step[agent]
    assert reset["arm_0"]["integrator_steps"] == 0 and step["arm_0"]["integrator_steps"] > 0
    assert reset["arm_0"]["reward_error"] == 0.0 and step["arm_0"]["reward_error"] < 0.0
    env = gym.make("apf_envs/PlanarArms-v0", **kwargs).unwrapped
    _, reset = env.reset(seed=0)
    step = env.step(np.zeros(env.action_space.shape, np.float32))[4]
    assert _layout(reset) == _layout(step) and list(reset) == list(step)
    vec = PlanarArmsVectorEnv(num_envs=2, **kwargs)
    _, reset = vec.reset(seed=0)
    step = vec.step(np.zeros(vec.action_space.shape, np.float32))[4]
    assert set(reset) == set(step) and set(reset["arms"]["arm_1"]) == set(step["arms"]["arm_1"])
    assert all(reset[k].dtype == step[k].dtype for k in reset if not isinstance(reset[k], dict))


def test_the_closest_pair_is_an_index_into_the_names_table():
    par = planar_arms_v0.parallel_env()
    _, infos = par.reset(seed=0)
    names = par.pair_names
    assert isinstance(names, tuple) and len(names) == par.scene.pairs().shape[0]
    for info in infos.values():
        k = info["closest_pair_index"]
        assert isinstance(k, int) and 0 <= k < len(names)
        assert par.pair_name(k) == names[k] and " / " in names[k]
    # the env-level info names the pair of the arm with the smallest clearance
    env = gym.make("apf_envs/PlanarArms-v0").unwrapped
    _, info = env.reset(seed=0)
    arm = min(info["arms"].values(), key=lambda a: a["clearance"])
    assert info["closest_pair_index"] == arm["closest_pair_index"] and env.pair_names == names
    vec = PlanarArmsVectorEnv(num_envs=2)
    _, vinfo = vec.reset(seed=0)
    assert vinfo["closest_pair_index"].dtype == np.int64 and vec.pair_name(int(vinfo["closest_pair_index"][0]))
    assert par.pair_name(-1) == ""
    for bad in (len(names), -2, 1.0, True, "0"):
        with pytest.raises(ValueError, match="pair index must be an integer"):
            par.pair_name(bad)


def test_every_env_declares_its_constraint():
    envs = [planar_arms_v0.parallel_env(), planar_arms_v0.parallel_env(shield=None, limits=True),
            gym.make("apf_envs/PlanarArms-v0", exact_audit=False), gym.make("apf_envs/PaperArms-v0"),
            gym.make_vec("apf_envs/PlanarArms-v0", num_envs=2, vectorization_mode="vector_entry_point")]
    for env in envs:
        c = env.unwrapped.constraint
        assert env.unwrapped.cost_budget == c.cost_budget == env.metadata["cost_budget"] == 0.0
        assert c.cost_key == "cost" and c.shield == env.unwrapped.config.shield
        assert c.certified == (c.shield in ("apf", "spheres"))
        audit = env.unwrapped.config.exact_audit
        jointed = any(arm.joint_limits is not None for arm in env.unwrapped.scene.arms)  # every preset (issue 23)
        assert c.margin_keys == ("clearance",) + (("exact_clearance",) if audit else ()) + (
            ("joint_limit_clearance",) if jointed else ())


@pytest.mark.parametrize("limits", [False, True])
def test_cost_is_one_exactly_when_a_declared_margin_is_not_positive(limits):
    """Unshielded full-torque random actions collide (and, with limits, reach the joint limits):
    on every step of every live arm, cost == 1 if and only if some declared margin is <= 0."""
    vec = PlanarArmsVectorEnv(num_envs=16, shield=None, control="torque", task="random", limits=limits,
                              arm_termination="together", max_cycles=60)
    keys = vec.constraint.margin_keys
    rng = np.random.default_rng(0)
    vec.reset(seed=0)
    hits = steps = 0
    for _ in range(60):
        _, _, _, _, info = vec.step(rng.choice([-1.0, 1.0], size=vec.action_space.shape))
        for agent in vec._task.agents:
            arm = info["arms"][agent]
            live = arm["_cost"]
            unsafe = np.any([arm[k] <= 0 for k in keys], axis=0)
            np.testing.assert_array_equal(arm["cost"][live] == 1.0, unsafe[live])
            hits += int(np.sum(unsafe[live]))
            steps += int(np.sum(live))
    assert hits > 0 and steps > hits  # both sides of the equivalence were exercised


# -- TorchRL -----------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["paper", "random", "crossing"])
@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_torchrl_check_env_specs_and_rollout(task, control):
    from torchrl.envs.utils import check_env_specs

    from apf_envs.benchmarl import torchrl_env

    env = torchrl_env(task=task, control=control, seed=0)
    assert list(env.group_map) == ["arm"] and env.group_map["arm"] == ["arm_0", "arm_1"]
    check_env_specs(env, seed=0)
    td = env.rollout(20)
    assert td.batch_size == (20,) and td["next", "arm", "observation"].shape == (20, 2, 82)
    assert td["next", "state"].shape == (20, 92)
    info = td["next", "arm", "info"]
    assert float(info["cost"].sum()) == 0.0 and bool((info["exact_clearance"] > 0).all())
    assert bool((info["integrator_steps"] >= 1).all()) and bool((td["arm", "info", "t"][0] == 0).all())


def test_torchrl_filter_shield_and_each_arm_on_its_own():
    """The CBF filter's info keys (present at reset too), and arm_termination="each": TorchRL
    masks the arm that finished (use_mask), over a run where the paper task's arms finish apart."""
    from torchrl.envs.utils import check_env_specs

    from apf_envs.benchmarl import torchrl_env

    env = torchrl_env(shield="cbf", control="torque", limits=True, seed=0)
    check_env_specs(env, seed=0)
    assert "filter_status" in env.observation_spec["arm", "info"].keys()
    import torch

    each = torchrl_env(seed=0, ctrl_dt=0.05, max_cycles=300)
    assert each.use_mask
    check_env_specs(each, seed=0)

    def pd(td):  # a = 0: the paper's PD law, which takes arm_0 to its goal first
        return td.set(("arm", "action"), torch.zeros(2, 4))

    td = each.rollout(200, policy=pd, break_when_any_done=False)
    mask, done = td["next", "arm", "mask"], td["next", "arm", "done"].squeeze(-1)
    apart = torch.nonzero(~mask[:, 0] & mask[:, 1]).flatten()  # arm_0 finished, arm_1 still live
    k = int(apart[0])
    assert bool(mask[:k].all()) and bool(done[k, 0]) and bool(td["next", "arm", "info", "success"][k, 0])
    # the episode goes on for arm_1 (no reset: its time runs on) until it succeeds too
    t = td["next", "arm", "info", "t"][:, 1]
    end = int(torch.nonzero(td["next", "done"].flatten())[0])
    assert end > k and bool((t[k:end + 1].diff() > 0).all()) and bool(td["next", "arm", "info", "success"][end, 1])


# -- BenchMARL ---------------------------------------------------------------------------------
def _tiny_args(tmp_path, **kw):
    from train.benchmarl import Args

    settings = dict(max_frames=200, frames_per_batch=100, n_envs=2, minibatch_iters=2, minibatch_size=50,
                    max_cycles=40, evaluation_interval=100, evaluation_episodes=1, run_dir=str(tmp_path))
    return Args(**(settings | kw))


def test_benchmarl_tiny_mappo_run_trains_and_counts_safety(tmp_path):
    from train.benchmarl import build_experiment, main

    experiment, _ = build_experiment(_tiny_args(tmp_path / "probe"), tmp_path / "probe")
    assert experiment.group_map == {"arm": ["arm_0", "arm_1"]} and experiment.continuous_actions
    experiment.close()
    # with the preset's limits the shield also guards the joint limits, which keep each first link
    # off its mount (the one pair it does not guard): 0 collisions of any kind under the APF shield
    summary = main(_tiny_args(tmp_path, algorithm="mappo", limits=True))
    assert summary["frames"] == 200 and summary["iterations"] == 2
    assert summary["steps"] == 400 and summary["episodes"] == 8  # two arms per frame; 40-step episodes
    assert summary["collisions"] == 0 and summary["overlaps"] == 0 and summary["min_exact_clearance"] > 0
    assert summary["shield_active_fraction"] > 0  # the random early policy does push the arms together
    assert summary["evaluation"]["steps"] > 0 and summary["evaluation"]["collisions"] == 0
    assert json.loads((tmp_path / "safety.json").read_text()) == summary
    record = json.loads((tmp_path / "args.json").read_text())
    assert record["env_kwargs"]["task"] == "crossing" and record["algo"] == "benchmarl_mappo"
    # BenchMARL logged the training (csv) with the task's safety counters
    scalars = {p.name for p in tmp_path.rglob("*.csv")}
    assert {"train_arm_loss_objective.csv", "safety_collisions.csv", "safety_min_exact_clearance.csv"} <= scalars
    loss = next(tmp_path.rglob("train_arm_loss_objective.csv")).read_text().split()
    assert len(loss) == 2 and all(math.isfinite(float(row.split(",")[1])) for row in loss)


def test_benchmarl_task_refuses_what_it_cannot_run(tmp_path):
    from apf_envs.benchmarl import PlanarArmsTask
    from train.benchmarl import check_args

    task = PlanarArmsTask.RANDOM.get_task()
    assert task.config == {"arm_termination": "together"} and task.max_steps(None) == 1500
    with pytest.raises(ValueError, match="arm_termination='together'"):
        PlanarArmsTask.CROSSING.get_task({"arm_termination": "each"})
    with pytest.raises(ValueError, match="is task='paper'"):
        PlanarArmsTask.PAPER.get_task({"task": "random"})
    with pytest.raises(TypeError, match="unknown keyword argument"):
        PlanarArmsTask.PAPER.get_task({"max_cylces": 10})
    with pytest.raises(ValueError, match="continuous"):
        task.get_env_fun(1, False, 0, "cpu")
    with pytest.raises(ValueError, match="multiple of --frames-per-batch"):
        check_args(_tiny_args(tmp_path, checkpoint_interval=150))
    with pytest.raises(ValueError, match="--n-envs"):
        check_args(_tiny_args(tmp_path, n_envs=3))


def test_a_missing_marl_extra_names_it(monkeypatch):
    from apf_envs._optional import MissingExtraError

    monkeypatch.setitem(sys.modules, "benchmarl", None)  # import benchmarl now fails
    monkeypatch.delitem(sys.modules, "apf_envs.benchmarl", raising=False)
    with pytest.raises(MissingExtraError, match=r"apf-envs\[marl\]"):
        import apf_envs.benchmarl  # noqa: F401


# -- skrl and Tianshou ---------------------------------------------------------------------------
def test_skrl_pettingzoo_wrapper_and_one_ippo_update(tmp_path):
    import torch
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.multi_agents.torch.base import ExperimentCfg
    from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils.model_instantiators.torch import deterministic_model, gaussian_model

    env = wrap_env(planar_arms_v0.parallel_env(task="random", arm_termination="together"), wrapper="pettingzoo")
    obs, _ = env.reset()
    assert env.possible_agents == ["arm_0", "arm_1"] and obs["arm_0"].shape == (1, 82)
    _, rewards, terminated, _, _ = env.step({a: torch.zeros((1, 4)) for a in env.possible_agents})
    assert rewards["arm_0"].shape == (1, 1) and not terminated["arm_1"].any()
    net = [{"name": "net", "input": "OBSERVATIONS", "layers": [16], "activations": "tanh"}]
    models = {a: {"policy": gaussian_model(observation_space=env.observation_space(a), action_space=env.action_space(a),
                                           device=env.device, network=net, output="ACTIONS"),
                  "value": deterministic_model(observation_space=env.observation_space(a),
                                               action_space=env.action_space(a), device=env.device, network=net,
                                               output="ONE")} for a in env.possible_agents}
    for a in env.possible_agents:  # skrl's lazy layers take their shapes from a first call
        models[a]["policy"].act({"observations": torch.zeros(1, 82), "states": None}, role="policy")
    before = [p.detach().clone() for p in models["arm_0"]["policy"].parameters()]
    # skrl 2.1.1 refuses an empty dict default as "keys that do not match the agents": give them per agent
    per_agent = {k: {a: {} for a in env.possible_agents} for k in (
        "learning_rate_scheduler_kwargs", "observation_preprocessor_kwargs", "state_preprocessor_kwargs",
        "value_preprocessor_kwargs")}
    cfg = IPPO_CFG(rollouts=8, learning_epochs=1, mini_batches=1, **per_agent,
                   experiment=ExperimentCfg(directory=str(tmp_path), write_interval=0, checkpoint_interval=0))
    agent = IPPO(possible_agents=env.possible_agents, models=models, cfg=cfg, device=env.device,
                 memories={a: RandomMemory(memory_size=8, num_envs=env.num_envs, device=env.device)
                           for a in env.possible_agents},
                 observation_spaces=env.observation_spaces, state_spaces=env.state_spaces,
                 action_spaces=env.action_spaces)
    SequentialTrainer(env=env, agents=agent, cfg={"timesteps": 8, "headless": True, "disable_progressbar": True,
                                                  "close_environment_at_exit": False}).train()
    after = list(models["arm_0"]["policy"].parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after))  # one update, after 8 rollout steps


def test_tianshou_pettingzoo_wrapper_plays_the_aec_turns():
    """Tianshou 2.0.1's ``PettingZooEnv`` wraps the AEC form (``planar_arms_v0.env``): the arms
    take turns, the rewards come as one list per step, the infos are the env's."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from tianshou.env import PettingZooEnv

    env = PettingZooEnv(planar_arms_v0.env(task="random", max_cycles=3))
    obs, info = env.reset(seed=0)
    assert obs["agent_id"] == "arm_0" and obs["obs"].shape == (82,) and "cost" in info
    turns, rewards = [], []
    for _ in range(6):  # three cycles of two turns, then the truncation
        obs, rew, term, trunc, info = env.step(np.zeros(4, np.float32))
        turns.append(obs["agent_id"])
        rewards.append(list(rew))
    assert turns[:4] == ["arm_1", "arm_0", "arm_1", "arm_0"]
    assert rewards[1][0] < 0 and rewards[1][1] < 0  # every arm's reward once a cycle is complete
    assert trunc and not term and info["cost"] == 0.0
