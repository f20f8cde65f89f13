"""The envs in TorchRL and BenchMARL: ``torchrl_env`` and the BenchMARL task ``PlanarArmsTask``.

``torchrl_env(**kwargs)`` is ``torchrl.envs.PettingZooWrapper`` around
``planar_arms_v0.parallel_env(**kwargs)``: one group ``"arm"`` of every arm, the global state,
and every info key under ``("arm", "info")`` (float32, the same keys at reset as at step).

``PlanarArmsTask`` is a BenchMARL task enum (BenchMARL's "custom task" recipe: a
``TaskClass`` that builds the TorchRL env, and a ``Task`` enum whose members name the tasks,
``benchmarl/environments/pettingzoo/common.py`` is the model): ``PAPER``, ``RANDOM`` and
``CROSSING`` are the env's ``task`` argument; the task config is any other env keyword
argument::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from apf_envs.benchmarl import PlanarArmsTask

    task = PlanarArmsTask.CROSSING.get_task({"base_separation": 2.5, "max_cycles": 500})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
               critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

BenchMARL's algorithms train a fixed group of agents (they do not read TorchRL's agent
``"mask"``), so the task runs the arms' episodes together (``arm_termination="together"``,
the env manual's Episode End) and refuses ``"each"``. ``log_info`` adds the safety counters
of every collected batch (``safety_counts``: collisions, exact overlaps, the smallest exact
clearance, ...) to BenchMARL's logs. ``train/benchmarl.py`` runs an experiment from the command line.
"""

from __future__ import annotations

import math

from ._optional import require

require("benchmarl", "marl", "the BenchMARL task (apf_envs.benchmarl)")

import torch  # noqa: E402
from benchmarl.environments.common import Task  # noqa: E402
from benchmarl.environments.pettingzoo.common import PettingZooClass  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.envs import PettingZooWrapper  # noqa: E402

from . import planar_arms_v0  # noqa: E402
from .envs.core import make_config  # noqa: E402

__all__ = ["PlanarArmsClass", "PlanarArmsTask", "safety_counts", "torchrl_env"]


def torchrl_env(device="cpu", seed: int | None = None, **kwargs) -> PettingZooWrapper:
    """``planar_arms_v0.parallel_env(**kwargs)`` as a TorchRL env (``PettingZooWrapper``, one
    group ``"arm"``, the global state under ``"state"``). The episode ends when every arm's has,
    as in the env (``done_on_any=False``; TorchRL's default for a parallel env ends it at the
    first arm done). With ``arm_termination="each"`` (the env's default) an arm can finish
    before the others: TorchRL then needs ``use_mask=True``, set here, and ``("arm", "mask")``
    is False for an arm from the step it finished on."""
    env = planar_arms_v0.parallel_env(**kwargs)
    return PettingZooWrapper(env, return_state=True, use_mask=env.config.arm_termination == "each",
                             done_on_any=False, categorical_actions=True, device=device, seed=seed)


def safety_counts(batch) -> dict[str, float]:
    """The safety counters of a TorchRL batch of the env, over every agent step in it (every
    ``("next", group, "info")``; the counts of ``train.common.SafetyCounter``, per arm):
    ``steps``, ``collisions`` (``cost > 0``), ``overlaps`` (``exact_clearance <= 0``),
    ``mount_contacts`` (``mount_clearance <= 0``), ``shield_active`` steps, with limits
    ``saturated`` (``torque_saturated``), ``fallbacks`` and ``unguarded`` steps (0 where the env has
    no such key), ``episodes`` (agent steps that end an episode) and ``successes`` (those with
    ``success``), and ``min_exact_clearance`` [m] (inf without the exact audit)."""
    out = dict.fromkeys(("steps", "collisions", "overlaps", "mount_contacts", "shield_active", "saturated",
                         "fallbacks", "unguarded", "episodes", "successes"), 0.0)
    out["min_exact_clearance"] = math.inf
    nxt = batch.get("next")
    for group in nxt.keys():
        entry = nxt.get(group)
        info = entry.get("info", None) if isinstance(entry, TensorDictBase) else None
        if info is None or "cost" not in info.keys():
            continue
        cost = info.get("cost")
        done = entry.get("done").reshape(cost.shape) if "done" in entry.keys() else torch.zeros_like(cost, dtype=bool)
        out["steps"] += cost.numel()
        out["collisions"] += float((cost > 0).sum())
        out["shield_active"] += float((info.get("shield_active") > 0).sum())
        out["episodes"] += float(done.sum())
        out["successes"] += float((done & (info.get("success") > 0)).sum())
        for key, name in (("exact_clearance", "overlaps"), ("mount_clearance", "mount_contacts")):
            if key in info.keys():
                out[name] += float((info.get(key) <= 0).sum())
        for key, name in (("torque_saturated", "saturated"), ("fallback", "fallbacks"), ("unguarded", "unguarded")):
            if key in info.keys():
                out[name] += float((info.get(key) > 0).sum())
        if "exact_clearance" in info.keys() and cost.numel():
            out["min_exact_clearance"] = min(out["min_exact_clearance"], float(info.get("exact_clearance").min()))
    return out


class PlanarArmsClass(PettingZooClass):
    """The BenchMARL ``TaskClass`` of the env: ``name`` is the env's ``task`` (upper case), the
    config any other keyword argument of ``planar_arms_v0.parallel_env``. The spec methods are
    BenchMARL's PettingZoo ones (one group, observation, info, the global state)."""

    def __init__(self, name: str, config: dict):
        config = dict(config or {})
        task = name.lower()
        if config.get("task", task) != task:
            raise ValueError(f"PlanarArmsTask.{name} is task={task!r}; its config says task={config['task']!r} "
                             f"(drop the key, or use PlanarArmsTask.{str(config['task']).upper()})")
        config.pop("task", None)
        if config.get("arm_termination", "together") != "together":
            raise ValueError("BenchMARL's algorithms train a fixed group of agents (no agent mask), so the BenchMARL "
                             f"task needs arm_termination='together', got {config['arm_termination']!r}")
        config["arm_termination"] = "together"
        if "render_mode" in config:
            raise ValueError("the BenchMARL task sets render_mode itself ('rgb_array', used when the experiment "
                             "renders); drop render_mode from its config")
        make_config(task=task, **config)  # a typo or a bad value fails here, with the accepted names
        super().__init__(name=name, config=config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device):
        if not continuous_actions:
            raise ValueError("the arms' actions are continuous (Box(-1, 1)): use an algorithm with continuous "
                             "actions (e.g. MAPPO, IPPO, MASAC) and prefer_continuous_actions=True")
        kwargs = {"task": self.name.lower(), "render_mode": "rgb_array", **self.config}
        return lambda: torchrl_env(device=device, seed=seed, **kwargs)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_state(self) -> bool:
        return True

    def has_render(self, env) -> bool:
        return True

    def max_steps(self, env) -> int:
        return int(self.config.get("max_cycles", make_config().max_cycles))

    @staticmethod
    def log_info(batch) -> dict[str, float]:
        """``safety_counts`` of the collected batch, logged under ``safety/``."""
        return {f"safety/{key}": value for key, value in safety_counts(batch).items()}

    @staticmethod
    def env_name() -> str:
        return "apf_envs"


class PlanarArmsTask(Task):
    """BenchMARL tasks of ``planar_arms_v0``: the env's three built-in ``task`` values.
    ``get_task(config)`` takes the env's keyword arguments; ``get_task()`` (or
    ``get_from_yaml()``) the env's defaults; ``get_from_yaml(path)`` reads them from a yaml file."""

    PAPER = None
    RANDOM = None
    CROSSING = None

    @staticmethod
    def associated_class():
        return PlanarArmsClass

    def get_from_yaml(self, path: str | None = None) -> PlanarArmsClass:
        """The task with the env's defaults (no yaml of ours ships inside BenchMARL), or with the
        keyword arguments of the yaml file at ``path``."""
        if path is None:
            return self.get_task(config={})
        from benchmarl.utils import _read_yaml_config

        return self.get_task(config=dict(_read_yaml_config(path)))

