"""Episode videos: run an agent in ``apf_envs/PlanarArms-v0`` and write every frame to an mp4.

Frames stream from the env's ``rgb_array`` renderer into the writer, so a 15 s episode at
100 fps never holds 1500 frames in memory.
"""

from __future__ import annotations

import math

AGENTS = ("pd", "random")


def record_episode(out, agent="pd", seed: int | None = 0, **env_kwargs) -> dict:
    """Run one episode of ``agent`` and write it to ``out`` (mp4); returns a summary.

    agent: ``"pd"`` (the paper's law, ``apf_envs.pd.PDAgent``, toward the episode's goals),
    ``"random"`` (uniform actions, seeded with ``seed``) or an agent object with
    ``action(obs, env)`` (``agents.SB3Agent``: a trained policy); env_kwargs: any
    ``apf_envs/PlanarArms-v0`` argument (``scene``, ``task``, ``shield``, ``control``, ...).
    The summary: frames, simulated seconds, how the episode ended, total reward, the largest
    cost, the smallest clearance, exact clearance and certified floor over the episode.
    """
    import gymnasium as gym

    from .pd import PDAgent

    from ._optional import require

    require("pygame", "render", "recording videos")  # fail before the episode, not after it
    require("imageio", "render", "recording videos")
    if isinstance(agent, str) and agent not in AGENTS:
        raise ValueError(f"agent must be one of {AGENTS} or an object with action(obs, env), got {agent!r}")
    if not isinstance(agent, str) and not callable(getattr(agent, "action", None)):
        raise ValueError(f"agent must be one of {AGENTS} or an object with action(obs, env), got {agent!r}")
    steps = env_kwargs.get("max_cycles")  # gym.make's TimeLimit must not cut a longer episode short
    env = gym.make("apf_envs/PlanarArms-v0", render_mode="rgb_array", max_episode_steps=steps, **env_kwargs)
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    policy = PDAgent(base.scene, mode=base.config.control) if agent == "pd" else agent
    summary = {"agent": agent if isinstance(agent, str) else type(agent).__name__, "frames": 0, "end": "running",
               "reward": 0.0, "max_cost": 0.0, "min_clearance": info["clearance"],
               "min_exact_clearance": info.get("exact_clearance", math.nan),
               "min_certified_floor": info["certified_floor"]}

    def frames():
        yield env.render()
        state = obs
        while True:
            action = env.action_space.sample() if agent == "random" else policy.action(state, base)
            state, reward, terminated, truncated, info = env.step(action)
            summary["reward"] += reward
            summary["max_cost"] = max(summary["max_cost"], info["cost"])
            summary["min_clearance"] = min(summary["min_clearance"], info["clearance"])
            summary["min_certified_floor"] = min(summary["min_certified_floor"], info["certified_floor"])
            if "exact_clearance" in info:
                summary["min_exact_clearance"] = min(summary["min_exact_clearance"], info["exact_clearance"])
            yield env.render()
            if terminated or truncated:
                summary["end"] = "terminated" if terminated else "truncated"
                summary["t"] = info["t"]
                return

    from .render import write_video

    try:
        summary["frames"] = write_video(frames(), out, env.metadata["render_fps"])
    finally:
        env.close()
    summary["path"] = str(out)
    return summary
