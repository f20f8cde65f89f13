"""Parameter-sharing PPO: one policy, fed each arm's own observation, moves every arm of
``apf_envs.planar_arms_v0`` (the PettingZoo parallel env), through
``apf_envs.envs.sb3.SharedPolicyVecEnv`` (each arm of each env is one SB3 env entry).

    python -m train.ppo_shared --shield apf --total-timesteps 2000000
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from train.common import RunArgs, TaskArgs, resolve_run_dir, set_threads, train

ALGO = "ppo_shared"


@dataclass
class Args(TaskArgs, RunArgs):
    num_envs: int = 8
    """PettingZoo envs (each gives one SB3 entry per arm)"""
    n_steps: int = 256
    """rollout length per entry (a rollout is num_envs * arms * n_steps arm steps)"""
    batch_size: int = 256
    """minibatch size"""
    n_epochs: int = 10
    """epochs over each rollout"""
    learning_rate: float = 3e-4
    """Adam step size"""
    gamma: float = 0.99
    """discount per control period"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus"""
    log_std_init: float = -1.0
    """initial log std of the Gaussian policy (-1: std 0.37, so the untrained policy is the PD law plus noise)"""
    net_arch: tuple[int, ...] = (128, 128)
    """hidden layers of the policy and the value networks"""
    normalize_reward: bool = True
    """scale rewards by a running estimate of the return's std (VecNormalize, observations untouched)"""


def make_env(args: Args):
    """The SB3 VecEnv of every arm of ``args.num_envs`` PettingZoo envs, seeded (env k: seed + k * arms)."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from apf_envs import planar_arms_v0
    from apf_envs.envs.sb3 import SharedPolicyVecEnv

    env = SharedPolicyVecEnv([planar_arms_v0.parallel_env(**args.env_kwargs()) for _ in range(args.num_envs)])
    env.seed(args.seed)
    env = VecMonitor(env)
    if args.normalize_reward:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=args.gamma)
    return env


def main(args: Args) -> dict:
    """Train, save ``model.zip``, ``args.json``, ``safety.json`` and the logs in the run dir;
    returns the safety summary."""
    from stable_baselines3 import PPO

    set_threads(args.torch_threads)
    run_dir = resolve_run_dir(ALGO, args)
    env = make_env(args)
    model = PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                learning_rate=args.learning_rate, gamma=args.gamma, gae_lambda=args.gae_lambda,
                clip_range=args.clip_range, ent_coef=args.ent_coef, seed=args.seed, device="cpu",
                policy_kwargs=dict(log_std_init=args.log_std_init, net_arch=list(args.net_arch)), verbose=1)
    try:
        return train(model, ALGO, args, run_dir)
    finally:
        env.close()


if __name__ == "__main__":
    main(tyro.cli(Args))
