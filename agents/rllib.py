"""A policy trained by ``train/rllib.py`` (Ray RLlib, new API stack), behind the agents' interface.

The RLModule(s) are loaded from the run's checkpoint with RLlib's own ``RLModule.from_checkpoint``
(no Ray cluster is started); the agent acts with each module's deterministic action (the mean
of its Gaussian), clipped to the action box as RLlib's env runners clip it. RLlib checkpoints
contain pickles (the module's class and constructor arguments): load only checkpoints you trust.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from apf_envs._optional import require

FORMS = ("shared", "per-arm")
SHARED_POLICY = "shared"
"""the module id of the one policy every arm shares (``--policy shared``); per-arm modules are the agent ids"""
MODULE_DIR = "rl_module"
"""the run directory's export of the final MultiRLModule (``MultiRLModule.save_to_path``)"""


def module_class():
    """``agents.rllib_module.APFPPOTorchRLModule`` (the module class of every ``train/rllib.py`` policy),
    after checking that the ``rllib`` extra is installed."""
    require("ray.rllib", "rllib", "an RLlib policy")
    from agents.rllib_module import APFPPOTorchRLModule

    return APFPPOTorchRLModule


CHECKPOINT_PREFIX = "checkpoint_"
COMPLETE_MARK = "safety_state.json"
"""written into a checkpoint directory last (the counter totals at that iteration): its presence marks the
checkpoint complete"""


def complete_checkpoints(checkpoints_dir) -> list[Path]:
    """The complete checkpoints (``checkpoint_<iteration>`` with ``COMPLETE_MARK``) in ``checkpoints_dir``,
    oldest first."""
    found = []
    for p in Path(checkpoints_dir).glob(CHECKPOINT_PREFIX + "*"):
        suffix = p.name[len(CHECKPOINT_PREFIX):]
        if p.is_dir() and suffix.isdigit() and (p / COMPLETE_MARK).is_file():
            found.append((int(suffix), p))
    return [p for _, p in sorted(found)]


def last_complete(checkpoints_dir) -> Path | None:
    """The newest complete checkpoint in ``checkpoints_dir``, or None."""
    found = complete_checkpoints(checkpoints_dir)
    return found[-1] if found else None


def module_path(path) -> tuple[Path, Path]:
    """(run directory, MultiRLModule directory) of ``path``: a run directory of ``train/rllib.py``
    (its ``rl_module/`` export, else its last complete checkpoint) or one of its checkpoints."""
    path = Path(path)
    if (path / MODULE_DIR).is_dir():
        return path, path / MODULE_DIR
    if (path / "learner_group").is_dir():  # a checkpoint: <run>/checkpoints/checkpoint_N
        return path.parent.parent, path / "learner_group" / "learner" / "rl_module"
    ckpt = last_complete(path / "checkpoints") if (path / "checkpoints").is_dir() else None
    if ckpt is None:
        raise ValueError(f"{path} is not a run of train/rllib.py: it needs {MODULE_DIR}/ or a complete checkpoint "
                         f"in checkpoints/, found {sorted(p.name for p in path.glob('*'))}")
    return path, ckpt / "learner_group" / "learner" / "rl_module"


class RLlibAgent:
    """A saved RLlib policy acting in ``apf_envs/PlanarArms-v0``, as ``PDAgent.action`` does.

    path: a run directory of ``train/rllib.py`` (``args.json`` and ``rl_module/`` or checkpoints) or one
    of its checkpoint directories. ``args.json`` says the form: ``"shared"`` (one module, id
    ``"shared"``, for every arm) or ``"per-arm"`` (one module per agent id). Each arm's own
    observation (``env.arm_observations()``, the PettingZoo env's) goes to its module.
    deterministic: the mean action (else sampled from the module's Gaussian, with torch's global random
    state: ``torch.manual_seed`` seeds it).
    """

    def __init__(self, path, deterministic: bool = True):
        require("ray.rllib", "rllib", "loading an RLlib policy")
        import torch
        from ray.rllib.core.rl_module.rl_module import RLModule

        module_class()  # the checkpoints' pickles name it
        run_dir, modules_dir = module_path(path)
        if not (run_dir / "args.json").is_file():
            raise ValueError(f"{run_dir} has no args.json: not a run directory of train/rllib.py")
        record = json.loads((run_dir / "args.json").read_text())
        if record.get("framework") != "rllib":
            raise ValueError(f"{run_dir}/args.json is not an RLlib run's (framework {record.get('framework')!r})")
        self.form = record["form"]
        if self.form not in FORMS:
            raise ValueError(f"args.json form must be one of {FORMS}, got {self.form!r}")
        self.algo, self.env_kwargs, self.args = record["algo"], record["env_kwargs"], record["args"]
        self.agents = record["agents"]
        ids = [SHARED_POLICY] if self.form == "shared" else self.agents
        missing = [m for m in ids if not (modules_dir / m).is_dir()]
        if missing:
            raise ValueError(f"{modules_dir} lacks the modules {missing} (has "
                             f"{sorted(p.name for p in modules_dir.glob('*') if p.is_dir())})")
        # absolute: RLlib reads a relative path as a URI without a scheme
        self.modules = {m: RLModule.from_checkpoint(str((modules_dir / m).resolve())) for m in ids}
        for module in self.modules.values():
            module.eval()
        self._torch = torch
        self.deterministic = deterministic
        self.path = run_dir

    def _module(self, agent):
        return self.modules[SHARED_POLICY if self.form == "shared" else agent]

    def action(self, obs, env) -> np.ndarray:
        """The normalized flat action (nq,) for env ``env`` (unwrapped); ``obs`` (the flat state) is
        not used: each arm acts on its own observation."""
        torch = self._torch
        out = []
        with torch.no_grad():
            for agent, arm_obs in env.arm_observations().items():
                module = self._module(agent)
                logits = module.forward_inference({"obs": torch.as_tensor(arm_obs[None], dtype=torch.float32)})
                dist = module.get_inference_action_dist_cls().from_logits(logits["action_dist_inputs"])
                if self.deterministic:
                    dist = dist.to_deterministic()
                out.append(np.clip(dist.sample()[0].numpy(), -1.0, 1.0))
        return np.concatenate(out).astype(np.float32)
