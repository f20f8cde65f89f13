"""A policy trained by ``train/`` (stable-baselines3), behind the agents' interface.

SB3 model files are zip archives that contain pickles: loading one can run arbitrary code.
Load only files you trust (the ones you trained, or this repository's ``results/``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMS = ("centralized", "shared")


class SB3Agent:
    """A saved SB3 policy acting in ``apf_envs/PlanarArms-v0``, as ``PDAgent.action`` does.

    path: a run directory of ``train/`` (``model.zip`` and ``args.json``) or its ``model.zip``.
    ``args.json`` says the SB3 class and the form: ``"centralized"`` policies map the env's
    flat observation (the global state) to every arm's action; ``"shared"`` ones (parameter
    sharing, ``train.ppo_shared``) map each arm's own observation to that arm's action.
    ``env_kwargs`` is the env the policy was trained on. deterministic: the policy's mean
    action (else sampled from the policy, with SB3's own random state). A class stable_baselines3
    lacks (a subclass defined in ``train/``, such as ``train.ppo_lag.PPOLag``) is not imported:
    its policy alone is loaded (``model`` is then the SB3 policy, with the same ``predict``).
    """

    def __init__(self, path, deterministic: bool = True, device: str = "cpu"):
        from apf_envs._optional import require

        sb3 = require("stable_baselines3", "train", "loading a trained policy")
        path = Path(path)
        run_dir, model_path = (path, path / "model.zip") if path.is_dir() else (path.parent, path)
        if not model_path.is_file() or not (run_dir / "args.json").is_file():
            raise ValueError(f"{path} is not a run of train/: it needs model.zip and args.json, "
                             f"found {sorted(p.name for p in run_dir.glob('*'))}")
        record = json.loads((run_dir / "args.json").read_text())
        self.form = record["form"]
        if self.form not in FORMS:
            raise ValueError(f"args.json form must be one of {FORMS}, got {self.form!r}")
        cls = getattr(sb3, record["sb3_class"], None)
        self.model = cls.load(model_path, device=device) if cls is not None else _load_policy(model_path, record,
                                                                                               device)
        self.algo, self.env_kwargs, self.args = record["algo"], record["env_kwargs"], record["args"]
        self.deterministic = deterministic
        self.path = run_dir

    def action(self, obs, env) -> np.ndarray:
        """The normalized flat action (nq,) for env ``env`` (unwrapped) given its flat
        observation ``obs``."""
        if self.form == "shared":
            per_arm = np.stack(list(env.arm_observations().values()))
            action, _ = self.model.predict(per_arm, deterministic=self.deterministic)
            return action.reshape(-1)
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return action


def _load_policy(model_path: Path, record: dict, device: str):
    """The SB3 policy saved in ``model_path`` (its class, spaces, kwargs and weights), without the
    algorithm class that trained it (which may live in ``train/``): all that acting needs."""
    from stable_baselines3.common.save_util import load_from_zip_file

    data, params, _ = load_from_zip_file(model_path, device=device)
    if not data or "policy_class" not in data or "policy" not in params:
        raise ValueError(f"args.json names SB3 class {record['sb3_class']!r}, which stable_baselines3 lacks, and "
                         f"{model_path} holds no SB3 policy to load without it")
    policy = data["policy_class"](data["observation_space"], data["action_space"], lambda _: 0.0,
                                  **data.get("policy_kwargs", {}))
    policy.load_state_dict(params["policy"])
    policy.to(device)
    policy.set_training_mode(False)
    return policy
