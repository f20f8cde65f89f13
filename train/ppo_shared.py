"""Parameter-sharing PPO: one policy, fed each arm's own observation, moves every arm of
``apf_envs.planar_arms_v0`` (the PettingZoo parallel env), through
``apf_envs.envs.sb3.SharedPolicyVecEnv`` (each arm of each env is one SB3 env entry). The
hyperparameters are ``train.ppo``'s.

    python -m train.ppo_shared --shield apf --total-timesteps 3000000
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from train import ppo
from train.common import train

ALGO = "ppo_shared"


@dataclass
class Args(ppo.Args):
    num_envs: int = 8
    """PettingZoo envs (each gives one SB3 entry per arm; total_timesteps counts arm steps)"""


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
    return train(ALGO, args, make_env, lambda env: ppo.build_model(env, args))


if __name__ == "__main__":
    main(tyro.cli(Args))
