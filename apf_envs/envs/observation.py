"""The observation layout, stated once.

``ARM_BLOCKS`` lists the blocks of an arm's observation in order; ``STATE_BLOCKS`` those of
the global state. Everything else is derived from them: the spaces' bounds, the names of
``observation_layout``, the program the compiled fill runs (``kernel.observe_batch``: one row
``(feature, index, arm)`` per number, feature codes ``kernel.F_*``) and the manual's table.
"""

from __future__ import annotations

from typing import NamedTuple

import math

import numpy as np

from .. import kernel

__all__ = ["ARM_BLOCKS", "DQ_OBS_MAX", "ERR_OBS_MAX", "STATE_BLOCKS", "Block", "arm_program", "manual_table",
           "state_program"]

# Joint velocities and joint errors are clipped to these in the observation (never in the
# state the simulator integrates).
DQ_OBS_MAX = 50.0  # rad/s
ERR_OBS_MAX = 2 * math.pi  # rad


class Block(NamedTuple):
    """One block: ``name``; ``over``: its items, ``"joint"`` (each joint of the arm),
    ``"body"`` (each body the arm can meet: other arms' links, obstacles) or ``"pair"`` (each
    scene pair with a link of the arm; for the state, every scene pair); ``features``: the
    kernel feature codes of one item, one number each; ``bounds``: their bound names
    (``"one"``, ``"dq"``, ``"err"``, ``"position"``); ``size`` and ``content``: the manual's
    columns."""

    name: str
    over: str
    features: tuple[int, ...]
    bounds: tuple[str, ...]
    size: str
    content: str


K = kernel
OWN_BLOCKS = (
    Block("sin_q", "joint", (K.F_SIN_Q,), ("one",), "n_i each", "joint angles q_i [rad]"),
    Block("cos_q", "joint", (K.F_COS_Q,), ("one",), "", ""),
    Block("dq", "joint", (K.F_DQ,), ("dq",), "n_i", "joint velocities [rad/s], clipped to +-50"),
    Block("sin_goal", "joint", (K.F_SIN_GOAL,), ("one",), "n_i each", "goal joint angles [rad]"),
    Block("cos_goal", "joint", (K.F_COS_GOAL,), ("one",), "", ""),
    Block("error", "joint", (K.F_ERROR,), ("err",), "n_i", "q_i - goal_i [rad], clipped to +-2 pi"),
)
ARM_BLOCKS = OWN_BLOCKS + (
    Block("pose", "body", (K.F_X, K.F_Y, K.F_SIN_PHI, K.F_COS_PHI), ("position", "position", "one", "one"),
          "4 per body", "(x, y) of the centre relative to the arm's base [m], sin and cos of its angle, for "
          "every other arm's link and obstacle this arm is paired with"),
    Block("clearance", "pair", (K.F_CLEARANCE,), ("one",), "1 per pair",
          "clip((D - r) / rho, -1, 1) for every scene pair with a link of this arm (r of eq. (10); rho: "
          "the acting shield's, else the scene's)"),
)
STATE_BLOCKS = OWN_BLOCKS + (ARM_BLOCKS[-1],)


def _items(core, block: Block, i: int, state: bool) -> list[tuple[int, str]]:
    """(kernel index, name) of each item of ``block`` for arm i."""
    scene = core.scene
    if block.over == "joint":
        sl = core._slices[i]
        return [(j, "") for j in range(sl.start, sl.stop)]
    if block.over == "body":
        names = scene.body_names()
        return [(int(b), names[b]) for b in core._others[i]]
    pairs = range(len(core._pairs)) if state else np.flatnonzero(core._pair_mask[i])
    return [(int(p), scene.pair_name(int(p))) for p in pairs]


def _program(core, parts) -> tuple[np.ndarray, np.ndarray, list[tuple[str, int]]]:
    """Rows (M, 3) int64, bounds (M,) and the (name, length) layout of a list of (arm, block,
    state) parts. A joint block is one layout entry of n_i (``arm_<i>.<name>`` in the state);
    a body or pair block one entry per item, named after it."""
    rows, bounds, layout = [], [], []
    for i, block, state in parts:
        items = _items(core, block, i, state)
        R = core._position_bound(i)
        value = {"one": 1.0, "dq": DQ_OBS_MAX, "err": ERR_OBS_MAX, "position": R}
        for index, name in items:
            for feature, bound in zip(block.features, block.bounds):
                rows.append((feature, index, i))
                bounds.append(value[bound])
            if block.over != "joint":
                layout.append((f"{block.name}[{name}]", len(block.features)))
        if block.over == "joint":
            layout.append((f"arm_{i}.{block.name}" if state else block.name, len(items)))
    return np.asarray(rows, dtype=np.int64).reshape(-1, 3), np.asarray(bounds, dtype=float), layout


def arm_program(core, i: int):
    """Arm i's observation: (rows, bounds, layout) (see ``_program``)."""
    return _program(core, [(i, block, False) for block in ARM_BLOCKS])


def state_program(core):
    """The global state: every arm's own blocks in arm order, then every scene pair's
    clearance: (rows, bounds, layout)."""
    parts = [(i, block, True) for i in range(core.n_arms) for block in OWN_BLOCKS]
    return _program(core, parts + [(0, STATE_BLOCKS[-1], True)])


def manual_table(indent: str = "    ") -> str:
    """The manual's observation table (reStructuredText), from ``ARM_BLOCKS``."""
    w1, w2, w3 = 20, 17, 49
    rule = f"{'=' * w1}  {'=' * w2}  {'=' * w3}"
    lines = [rule, f"{'block':<{w1}}  {'size':<{w2}}  content", rule]
    merged = []
    for block in ARM_BLOCKS:
        name = {"pose": "pose[body]", "clearance": "clearance[pair]"}.get(block.name, block.name)
        if not block.size:  # the cos twin of the block before it
            prev = merged[-1]
            merged[-1] = (f"{prev[0]}, {name}", prev[1], prev[2])
            continue
        merged.append((name, block.size, block.content))
    for name, size, content in merged:
        words, text = content.split(), []
        line = ""
        for word in words:
            if line and len(line) + 1 + len(word) > w3:
                text.append(line)
                line = word
            else:
                line = f"{line} {word}".strip()
        text.append(line)
        lines.append(f"{name:<{w1}}  {size:<{w2}}  {text[0]}")
        lines += [f"{'':<{w1}}  {'':<{w2}}  {t}" for t in text[1:]]
    lines.append(rule)
    return "\n".join(indent + line for line in lines)
