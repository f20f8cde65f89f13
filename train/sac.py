"""SAC with centralized control: one policy moves every arm of ``apf_envs/PlanarArms-v0``, on
the native vector env (``gym.make_vec``, SAME_STEP autoreset, through
``apf_envs.envs.sb3.SB3VecEnv``). Off-policy: slower per env step than PPO on 2 cores, but
it reuses every transition.

    python -m train.sac --shield apf --total-timesteps 250000
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from train.common import RunArgs, TaskArgs, centralized_env, train

ALGO = "sac"


@dataclass
class Args(TaskArgs, RunArgs):
    num_envs: int = 4
    """sub-envs of the native vector env"""
    buffer_size: int = 300_000
    """replay buffer size [transitions]"""
    learning_starts: int = 5_000
    """env steps of the untrained policy before the first update"""
    batch_size: int = 256
    """minibatch size"""
    learning_rate: float = 3e-4
    """Adam step size"""
    gamma: float = 0.99
    """discount per control period"""
    tau: float = 0.005
    """target network soft-update rate"""
    gradient_steps: int = 1
    """gradient steps per vector step (of num_envs env steps)"""
    net_arch: tuple[int, ...] = (256, 256)
    """hidden layers of the actor and the critics"""


def make_env(args: Args):
    """The SB3 VecEnv of ``args.num_envs`` envs on the native vector env, seeded (seed + i)."""
    return centralized_env(args, args.num_envs)


def build_model(env, args: Args):
    """SB3's SAC with ``args``' hyperparameters on ``env`` (one update per vector step)."""
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", env, buffer_size=args.buffer_size, learning_starts=args.learning_starts,
               batch_size=args.batch_size, learning_rate=args.learning_rate, gamma=args.gamma, tau=args.tau,
               train_freq=1, gradient_steps=args.gradient_steps, seed=args.seed, device="cpu",
               policy_kwargs=dict(net_arch=list(args.net_arch)), verbose=1)


def main(args: Args) -> dict:
    """Train, save ``model.zip``, ``args.json``, ``safety.json`` and the logs in the run dir;
    returns the safety summary."""
    return train(ALGO, args, make_env, lambda env: build_model(env, args))


if __name__ == "__main__":
    main(tyro.cli(Args))
