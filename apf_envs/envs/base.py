"""What both env classes share besides the task: rendering, pickling, read-only views."""

from __future__ import annotations

import gymnasium
import numpy as np

from .core import RENDER_MODES as _MODES
from .core import ArmsCore, EnvConfig

RENDER_MODES = list(_MODES)  # the renderer's, as the list the ecosystems' metadata holds
SEED_ACCEPTED = "None or an int >= 0 (a Python or numpy integer; a bool is not a seed)"


def check_seed(seed, name: str = "seed"):
    """A reset's ``seed`` as the envs take it: None, or a whole number >= 0 given as a Python or
    numpy integer (returned as a Python int: ``np.int64(3)`` seeds as ``3`` does). A bool, a
    float, a str or a negative number is a ``ValueError`` naming ``name``."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"{name} must be {SEED_ACCEPTED}, got {seed!r}")
    return int(seed)


class _ArmsEnvMixin:
    """Rendering through ``apf_envs.render`` (pygame, imported on first use), pickling without
    the renderer, and the read-only views users audit an env with."""

    _task: ArmsCore
    _config: EnvConfig
    _renderer = None

    def _set_metadata(self):
        # render_fps follows ctrl_dt, so videos play in real time.
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self._config.ctrl_dt,
                         "cost_budget": self._task.constraint.cost_budget}
        self.render_mode = self._config.render_mode

    @property
    def scene(self):
        """The ``apf_envs.Scene`` this env simulates (frozen)."""
        return self._task.scene

    @property
    def config(self) -> EnvConfig:
        """Every keyword argument in effect (frozen)."""
        return self._config

    @property
    def dt(self) -> float:
        """Simulated seconds per env step [s]: ``ctrl_dt`` (as MuJoCo envs' ``dt``)."""
        return self._config.ctrl_dt

    @property
    def pair_names(self) -> tuple[str, ...]:
        """The names of the acting shield's terms (``"arm_0.link_3 / arm_1.link_3"``, ...),
        indexed by ``info["closest_pair_index"]``."""
        return self._task.pair_names

    def pair_name(self, index) -> str:
        """The name of term ``index``, an ``info["closest_pair_index"]`` (``""`` for -1: no term)."""
        return self._task.pair_name(index)

    @property
    def constraint(self):
        """The safety constraint this env declares for constrained-RL code
        (``apf_envs.envs.SafetyConstraint``: cost key, budget, margins, shield)."""
        return self._task.constraint

    @property
    def cost_budget(self) -> float:
        """The default per-episode budget on the summed ``cost`` (per agent in the PettingZoo
        env): 0, no contact (also ``metadata["cost_budget"]``)."""
        return self._task.constraint.cost_budget

    def joint_angles(self):
        """One (n_i,) array of joint angles [rad] per arm, in arm order (copies)."""
        return self._task.joint_angles()

    def joint_velocities(self):
        """One (n_i,) array of joint velocities [rad/s] per arm, in arm order (copies)."""
        return self._task.joint_velocities()

    def goals(self):
        """One (n_i,) array of goal joint angles [rad] per arm, in arm order (copies)."""
        return self._task.goals()

    def to_action(self, command):
        """The flat normalized action (nq,) commanding ``command``: joint targets [rad]
        (impedance) or policy torques [N m] (torque), all arms concatenated. For the
        paper's PD agent in impedance mode, ``to_action(goal)`` is 0."""
        return self._task.to_action(command)

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "You are calling render() without a render mode; pass render_mode='rgb_array' or 'human'.")
            return None
        if self._renderer is None:
            from ..render import Renderer

            c = self._config
            self._renderer = Renderer(self.scene, render_mode=self.render_mode, width=c.render_width,
                                      height=c.render_height, fps=self.metadata["render_fps"])
        q, goal, gap, exact = self._task.render_inputs()
        world = self._task.world_scene()
        overlay = None
        if self._config.render_overlay and len(gap):
            from ..render import nearest_overlay

            overlay = nearest_overlay(world, q, gap, exact)
        return self._renderer.frame(q, goals=goal, overlay=overlay, caption=f"t = {self._task.sim.t[0]:.2f} s",
                                    world=world)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None  # a pygame window or surface does not pickle; it is rebuilt on render()
        return state
