"""PPO with centralized control: one policy moves every arm of ``apf_envs/PlanarArms-v0``,
trained on the native vector env (``gym.make_vec``, SAME_STEP autoreset, through
``apf_envs.envs.sb3.SB3VecEnv``).

    python -m train.ppo --shield apf --total-timesteps 3000000
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from train.common import RunArgs, TaskArgs, centralized_env, train

ALGO = "ppo"


@dataclass
class Args(TaskArgs, RunArgs):
    num_envs: int = 16
    """sub-envs of the native vector env"""
    n_steps: int = 256
    """rollout length per sub-env (a rollout is num_envs * n_steps env steps)"""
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
    """The SB3 VecEnv of ``args.num_envs`` envs on the native vector env, seeded (seed + i)."""
    return centralized_env(args, args.num_envs, args.normalize_reward, args.gamma)


def build_model(env, args: Args):
    """SB3's PPO with ``args``' hyperparameters on ``env``."""
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
               learning_rate=args.learning_rate, gamma=args.gamma, gae_lambda=args.gae_lambda,
               clip_range=args.clip_range, ent_coef=args.ent_coef, seed=args.seed, device="cpu",
               policy_kwargs=dict(log_std_init=args.log_std_init, net_arch=list(args.net_arch)), verbose=1)


def main(args: Args) -> dict:
    """Train, save ``model.zip``, ``args.json``, ``safety.json`` and the logs in the run dir;
    returns the safety summary."""
    return train(ALGO, args, make_env, lambda env: build_model(env, args))


if __name__ == "__main__":
    main(tyro.cli(Args))
