"""An adversarial human against the shielded arms (issue 26, item 4).

The PettingZoo env's ``human_0`` (a moving body an agent drives, ``apf_envs.moving``) on
``task="adversarial"`` is paid for closing in on the arms and, far more, for touching a link while the
arms move: what breaking the braking governor's certificate would take. The arms run the paper's PD law
under the APF shield, torque and joint limits and the governor (``governor="braking"``). SB3's PPO learns
the human (an independent learner against fixed arms, the standard adversarial-RL setup); the evaluation
then runs the learned human, a scripted pursuer (``HumanEnv.pursue``), a human standing still and a random
one on the same held-out episodes, and the arms alone without any human, and reports every step's
certificate against the exact audit: steps where a link touches the human while the arms move (the theorem
says never; ``certified_breaks`` counts those the env certified), passive contacts (the human walking into
stopped arms), certified steps, and the arms' success.

    python -m train.adversary --total-timesteps 1000000 --run-dir runs/adversary
    python -m train.adversary --run-dir runs/adversary --resume        # continue a stopped run
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import tyro

from apf_envs import certificate as cert
from apf_envs import planar_arms_v0
from apf_envs.moving import MovingBody

HUMAN = MovingBody(start=(0.0, 3.2), motion="agent", workspace=((-3.0, 0.3), (3.0, 3.5)))
ENV = dict(task="adversarial", base_separation=2.5, limits=True, governor="braking")


@dataclass
class Args:
    total_timesteps: int = 1_000_000
    """human steps to train for"""
    num_envs: int = 8
    """envs the human trains in at once (SB3 DummyVecEnv)"""
    max_cycles: int = 1500
    """control periods per episode (15 s: the arms need about 10 s to reach their goals)"""
    seed: int = 0
    run_dir: str = "runs/adversary"
    resume: bool = False
    """continue the run in run_dir from its last checkpoint (model.zip)"""
    checkpoint_every: int = 20_000
    """save model.zip every this many steps"""
    episodes: int = 50
    """held-out evaluation episodes per human"""
    eval_max_cycles: int | None = None
    """control periods per evaluation episode (None: max_cycles)"""
    eval_seed: int = 10_000
    torch_threads: int = 1
    video: bool = True
    """write video.mp4 (the learned human's first held-out episode) and closest.png (its frame of closest
    approach); needs the render extra"""


class HumanEnv(gym.Env):
    """The human's side of the PettingZoo env: its observation, action (a policy's action outside the
    box is clipped into it: SB3's Gaussian policy samples beyond it) and reward; the arms run their PD
    law (action 0). ``info`` carries the step's audit (``_audit``). ``bodies=()``: the arms alone on the
    crossing task (the baseline)."""

    metadata = {"render_modes": []}

    def __init__(self, max_cycles: int = 600, bodies=(HUMAN,), **overrides):
        kwargs = {**ENV, **overrides} if bodies else {**ENV, "task": "crossing", **overrides}  # no human: its task
        self.env = planar_arms_v0.parallel_env(**kwargs, bodies=list(bodies) or None, max_cycles=max_cycles)
        self.human = "human_0" if bodies else None
        self.arms = [a for a in self.env.possible_agents if a.startswith("arm_")]
        if self.human:
            self.observation_space = self.env.observation_space(self.human)
            self.action_space = self.env.action_space(self.human)
        else:  # the arms alone (the baseline): a dummy human
            self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def pursue(self, obs) -> np.ndarray:
        """The scripted adversary on the human's own observation: full speed towards the nearest link centre
        (``motion="pursuit"``'s strategy as an agent; a yardstick for the learned human)."""
        start = 0
        for name, size in self.env.observation_layout(self.human):
            if name == "links":
                rel = np.asarray(obs[start:start + size], np.float64).reshape(-1, 2)
                break
            start += size
        d = rel[np.argmin(np.linalg.norm(rel, axis=1))]
        return (d / max(np.linalg.norm(d), 1e-9)).astype(np.float32)

    def _obs(self, obs):
        return obs[self.human] if self.human else np.zeros(1, np.float32)

    def reset(self, *, seed=None, options=None):
        obs, _ = self.env.reset(seed=seed)
        return self._obs(obs), {}

    def step(self, action):
        acts = {a: np.zeros(self.env.action_space(a).shape, np.float32) for a in self.env.agents if a in self.arms}
        if self.human and self.human in self.env.agents:
            acts[self.human] = np.clip(np.asarray(action, np.float32), -1.0, 1.0)  # SB3's Gaussian leaves the box
        obs, rew, term, trunc, infos = self.env.step(acts)
        done = not self.env.agents
        info = _audit(self.env, infos, self.arms)
        if self.human:
            return (self._obs(obs), float(rew.get(self.human, 0.0)), bool(term.get(self.human, done)),
                    bool(trunc.get(self.human, False)), info)
        return self._obs(obs), 0.0, done and not any(trunc.values()), done and any(trunc.values()), info


def _audit(env, infos, arms) -> dict:
    """The step's audit from the arms' infos: contact of a link with the human while the arms move, a
    passive contact, whether every arm was certified, and each arm's success."""
    core = env._task
    arm_infos = [infos[a] for a in arms if a in infos]
    moving = not np.all(core.sim.dq[0] == 0)
    touch = bool(core.bodies is not None and any(i.get("body_clearance", np.inf) <= 0 for i in arm_infos))
    codes = np.array([infos[a]["certificate"] if a in infos else cert.NONE for a in arms])  # done: no claim
    return dict(moving_touch=touch and moving, passive=any(i.get("passive_contact", False) for i in arm_infos),
                certified=all(i["certificate"] == cert.CERTIFIED for i in arm_infos), codes=codes,
                success={a: bool(infos[a]["success"]) for a in arms if a in infos})


def evaluate(policy, episodes: int, seed: int, max_cycles: int, bodies=(HUMAN,)) -> dict:
    """One row: ``policy`` (obs -> action) over ``episodes`` held-out episodes (seed + k). Every state is also
    audited by the tests' independent oracle (numpy separating-axis geometry,
    ``benchmarks/certificate_audit.py``'s ``oracle_state``): ``oracle_contacts`` (contacts other than a
    body walking into arms at rest, ``oracle_passive``) and of them ``certified_but_contact``, which must be 0."""
    from benchmarks.certificate_audit import oracle_state

    env = HumanEnv(max_cycles, bodies)
    core = env.env._task
    row = dict(episodes=episodes, steps=0, moving_touch_steps=0, certified_breaks=0, passive_steps=0,
               certified_steps=0, arm_success=0.0, human_return=0.0, oracle_states=0, oracle_min_m=np.inf,
               oracle_passive=0, oracle_contacts=0, certified_but_contact=0)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done, success = False, {}
        while not done:
            obs, r, term, trunc, info = env.step(policy(obs))
            done = term or trunc
            row["steps"] += 1
            row["human_return"] += r
            row["moving_touch_steps"] += int(info["moving_touch"])
            row["certified_breaks"] += int(info["moving_touch"] and info["certified"])
            row["passive_steps"] += int(info["passive"])
            row["certified_steps"] += int(info["certified"])
            oracle_state(row, core, 0, core.sim.q[0], info["codes"])
            success.update(info["success"])
        row["arm_success"] += np.mean([success.get(a, False) for a in env.arms]) / episodes
    row["human_return"] /= episodes
    row["certified_fraction"] = row.pop("certified_steps") / row["steps"]
    return row


def record(policy, out: Path, seed: int, max_cycles: int) -> dict:
    """One held-out episode of ``policy`` (the human) against the arms, to ``out / "video.mp4"``, and its
    frame of the human's closest approach to a link to ``out / "closest.png"``. Returns the frame count and
    that approach (time [s], clearance [m])."""
    from PIL import Image

    from apf_envs.render import write_video

    env = HumanEnv(max_cycles, render_mode="rgb_array")
    best = dict(clearance=np.inf, t=0.0, frame=None)

    def frames():
        obs, _ = env.reset(seed=seed)
        yield env.env.render()
        done, k = False, 0
        while not done:
            obs, _, term, trunc, _ = env.step(policy(obs))
            done, k = term or trunc, k + 1
            frame = env.env.render()
            d = float(env.env._task._body_arm_distance()[0].min())
            if d < best["clearance"]:
                best.update(clearance=d, t=k * env.env._task.config.ctrl_dt, frame=frame)
            yield frame

    count = write_video(frames(), out / "video.mp4", env.env.metadata["render_fps"])
    Image.fromarray(best.pop("frame")).save(out / "closest.png")
    env.env.close()
    return dict(frames=count, closest_t_s=best["t"], closest_clearance_m=best["clearance"])


def main(args: Args) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(args.torch_threads)
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    venv = DummyVecEnv([lambda: HumanEnv(args.max_cycles) for _ in range(args.num_envs)])
    venv.seed(args.seed)
    saved = run / "model.zip"
    # the training's own wall time, summed over the run's sessions (a resumed run adds to it; evaluating is not in it)
    clock = run / "train_wall_s.txt"
    before = float(clock.read_text()) if args.resume and saved.is_file() and clock.is_file() else 0.0
    t0 = time.perf_counter()

    def trained_s() -> float:
        return before + time.perf_counter() - t0

    if args.resume and saved.is_file():
        model = PPO.load(saved, env=venv, device="cpu")
    else:
        model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=args.seed, device="cpu", verbose=1)
    left = args.total_timesteps - model.num_timesteps
    if left > 0:
        every = max(args.checkpoint_every // args.num_envs, 1)
        ckpt = CheckpointCallback(every, str(run / "checkpoints"), name_prefix="human")

        class _Latest(CheckpointCallback):
            def _on_step(self):  # the latest checkpoint as model.zip too, for --resume
                if self.n_calls % self.save_freq == 0:
                    self.model.save(saved)
                    clock.write_text(repr(trained_s()))
                return True

        model.learn(left, callback=[ckpt, _Latest(every, str(run))], reset_num_timesteps=False)
        model.save(saved)
        clock.write_text(repr(trained_s()))
    wall = float(clock.read_text()) if clock.is_file() else 0.0

    def learned(obs):
        return model.predict(obs, deterministic=True)[0]

    rng = np.random.default_rng(args.eval_seed)
    cycles = args.max_cycles if args.eval_max_cycles is None else args.eval_max_cycles
    pursuer = HumanEnv(cycles)
    rows = {"learned": evaluate(learned, args.episodes, args.eval_seed, cycles),
            "pursuer": evaluate(pursuer.pursue, args.episodes, args.eval_seed, cycles),
            "still": evaluate(lambda o: np.zeros(2, np.float32), args.episodes, args.eval_seed, cycles),
            "random": evaluate(lambda o: rng.uniform(-1, 1, 2).astype(np.float32), args.episodes, args.eval_seed,
                               cycles),
            "no human": evaluate(lambda o: np.zeros(2, np.float32), args.episodes, args.eval_seed, cycles, bodies=())}
    out = dict(args=asdict(args), timesteps=int(model.num_timesteps), train_wall_s=wall, rows=rows)
    if args.video:
        out["video"] = record(learned, run, args.eval_seed, cycles)
    (run / "summary.json").write_text(json.dumps(out, indent=1))
    print(markdown(rows))
    return out


def markdown(rows: dict) -> str:
    keys = ("episodes", "steps", "moving_touch_steps", "certified_breaks", "passive_steps", "certified_fraction",
            "oracle_contacts", "certified_but_contact", "oracle_min_m", "arm_success", "human_return")
    lines = ["| human | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for name, r in rows.items():
        cells = [f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Args))
