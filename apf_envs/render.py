"""pygame drawing of a scene, read-only over state: nothing here changes the simulation.

``Renderer.frame(q)`` draws one configuration; ``render_trajectory`` turns a (T, nq) run
into an mp4. pygame and imageio are the ``render`` extra and are imported only when a
renderer or writer is made, so ``import apf_envs.render`` works without them. The
``rgb_array`` mode draws on a plain ``pygame.Surface`` and needs no display.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from numbers import Real
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._optional import require
from .dynamics import body_poses, forward_kinematics
from .safe_distance import safe_distance
from . import shapes
from .scene import Scene

__all__ = [
    "ARM_COLOURS", "GOAL_COLOUR", "Overlay", "Renderer", "envelope_points", "nearest_overlay",
    "render_trajectory", "write_video",
]

ARM_COLOURS = ((31, 95, 191), (46, 158, 68), (230, 160, 0), (142, 68, 173), (22, 160, 133),
               (160, 150, 0))
GOAL_COLOUR = (220, 30, 30)
OBSTACLE_COLOUR = (90, 90, 90)
DECORATION_COLOUR = (190, 190, 190)
BACKGROUND_COLOUR = (250, 250, 247)
INK_COLOUR = (30, 30, 30)
ENVELOPE_COLOUR = (230, 0, 230)
RENDER_MODES = ("rgb_array", "human")
_MARGIN_PX = 12


class Overlay(NamedTuple):
    """The closest pair and its eq. (10) envelope, drawn over a frame.

    body_a, body_b: global body indices (``Scene.body_names()``); gap: D - r [m];
    exact: exact rectangle distance [m] or None; envelope: (K, 2) closed curve [m]."""

    body_a: int
    body_b: int
    gap: float
    exact: float | None
    envelope: np.ndarray


def _pygame():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no banner on stdout
    return require("pygame", "render", "rendering")


def _check_q(scene: Scene, q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (scene.nq,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be a finite flat array of shape ({scene.nq},) [rad] "
                         f"(all arms' joints), got shape {q.shape}"
                         + ("" if q.shape != (scene.nq,) else " with non-finite values"))
    return q


def _body_poses(scene: Scene, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """centers (n_bodies, 2) [m], angles (n_bodies,) [rad], joints (n_links + n_arms, 2) [m]."""
    kins = [forward_kinematics(arm, qi) for arm, qi in zip(scene.arms, scene.split(q))]
    return *body_poses(scene, kins), np.concatenate([k.joints for k in kins])


def envelope_points(scene: Scene, center_a, angle_a, size_a, angle_b, size_b, n: int = 96,
                    circle_b: bool = False, radius_a: float = 0.0, radius_b: float = 0.0) -> np.ndarray:
    """(n, 2) world points [m]: where body b's centre sits when D = r, both orientations held.

    ``center_a + r(theta) [cos theta, sin theta]`` for n equally spaced theta, with r the
    safe distance of eq. (10) in that direction (r depends on the centres only through the
    direction of p_b - p_a). This is the region the shield keeps b's centre out of.
    center_a: (2,) [m]; angle_a, angle_b: [rad]; size_a, size_b: (length, width) [m].
    circle_b: body b is a circle of diameter size_b[0] (r of ``circle_safe_distance``).
    radius_a, radius_b: the bodies' rounding radii [m] (``Scene.body_radii``; ``safe_distance``'s).
    """
    if not isinstance(n, (int, np.integer)) or n < 3:
        raise ValueError(f"n must be an integer >= 3 (points on the curve), got {n!r}")
    center_a = np.asarray(center_a, dtype=float)
    theta = np.linspace(0.0, 2.0 * math.pi, int(n), endpoint=False)
    u = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    if circle_b:
        radius_b = 0.5 * float(np.asarray(size_b, float)[0])
    r = safe_distance(center_a, angle_a, size_a, center_a + u, angle_b, size_b, scene.eps, scene.delta, radius_a,
                      radius_b)
    return center_a + r[:, None] * u


def nearest_overlay(scene: Scene, q, gap, exact=None) -> Overlay:
    """Overlay of the guarded pair with the smallest gap at flat q (nq,) [rad].

    gap: (P,) D - r [m] of every pair in ``scene.pairs()``; exact: (P,) exact distances [m]
    or None. The envelope is drawn around body a (the pair's first body)."""
    q = _check_q(scene, q, "q")
    pairs = scene.pairs()
    gap = np.asarray(gap, dtype=float)
    if gap.shape != (len(pairs),) or len(pairs) == 0:
        raise ValueError(f"gap must have shape ({len(pairs)},) (one D - r per scene.pairs() row), "
                         f"got {gap.shape}")
    if exact is not None and np.shape(exact) != gap.shape:
        raise ValueError(f"exact must be None or of shape {gap.shape}, got {np.shape(exact)}")
    k = int(np.argmin(gap))
    a, b = (int(i) for i in pairs[k])
    centers, angles, _ = _body_poses(scene, q)
    sizes = scene.body_sizes()
    radii = scene.body_radii()
    env = envelope_points(scene, centers[a], angles[a], sizes[a], angles[b], sizes[b], radius_a=radii[a],
                          radius_b=radii[b])
    return Overlay(a, b, float(gap[k]), None if exact is None else float(np.asarray(exact)[k]), env)


class Renderer:
    """Draws a scene at a joint configuration, as an (H, W, 3) uint8 array or in a window.

    render_mode: "rgb_array" (``frame`` returns the image) or "human" (a window, ``frame``
    returns None and waits to keep ``fps``). width, height: pixels, ints >= 16 (multiples
    of 16 keep mp4 encoders from resizing). The world->pixel map is fixed at construction.
    """

    def __init__(self, scene: Scene, render_mode: str = "rgb_array", width: int = 720,
                 height: int = 480, fps: float = 100.0, title: str = "apf-envs"):
        if render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 16:
                raise ValueError(f"{name} must be an integer >= 16 [px], got {v!r}")
        if isinstance(fps, bool) or not isinstance(fps, Real) or not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        self._pg = pg = _pygame()
        self.scene, self.render_mode, self.fps, self.title = scene, render_mode, float(fps), title
        self.width, self.height = int(width), int(height)
        pg.font.init()  # only fonts: a display would fail on a headless machine
        self._font = pg.font.Font(None, 20)
        self._surface = pg.Surface((self.width, self.height))
        self._window = self._clock = None
        self._sizes = scene.body_sizes()

        static = [shapes.outline_at(o.shape, o.center, o.angle, o.length, o.width)
                  for o in scene.obstacles + scene.decorations]
        reach = [np.asarray(a.base) + s * sum(a.lengths) for a in scene.arms for s in (-1.0, 1.0)]
        pts = np.concatenate(static + [np.reshape(reach, (-1, 2))])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = np.maximum(hi - lo, 1e-9)
        self._scale = float(min((self.width - 2 * _MARGIN_PX) / span[0],
                                (self.height - 2 * _MARGIN_PX) / span[1]))
        self._mid = 0.5 * (lo + hi)
        # Static bodies never move, so their pixel shapes are computed once.
        self._obstacles = [self._shape(o) for o in scene.obstacles]
        self._decorations = [self._shape(o) for o in scene.decorations]

    def world_to_pixel(self, xy) -> np.ndarray:
        """(..., 2) world points [m] -> (..., 2) float pixel coordinates (x right, y down)."""
        d = (np.asarray(xy, dtype=float) - self._mid) * self._scale
        return np.stack([0.5 * self.width + d[..., 0], 0.5 * self.height - d[..., 1]], axis=-1)

    def _pix(self, xy) -> list:
        return np.rint(self.world_to_pixel(xy)).astype(int).tolist()

    def _shape(self, o) -> list:
        """Obstacle o's outline [px] (its shape's drawing)."""
        return self._pix(shapes.outline_at(o.shape, o.center, o.angle, o.length, o.width))

    def _fill(self, colour, outline):
        self._pg.draw.polygon(self._surface, colour, outline)

    def frame(self, q, goals=None, overlay: Overlay | None = None, caption: str | None = None,
              world: Scene | None = None):
        """Draw flat q (nq,) [rad]; goals (nq,) [rad] outlined in red; overlay; caption text.
        world: the env's own world (a scene of the same arms, with its bases, obstacles and
        masses: ``randomize``); default the renderer's scene. The view stays the scene's.

        Returns an (height, width, 3) uint8 array in "rgb_array" mode, None in "human"."""
        pg, surf, scene = self._pg, self._surface, self.scene if world is None else world
        q = _check_q(scene, q, "q")
        surf.fill(BACKGROUND_COLOUR)
        for shape in self._decorations:
            self._fill(DECORATION_COLOUR, shape)
        obstacles = self._obstacles if world is None else [self._shape(o) for o in world.obstacles]
        for shape in obstacles:
            self._fill(OBSTACLE_COLOUR, shape)
        n_links = scene.n_links
        owner = scene.link_owner()
        link_shapes = [k for arm in scene.arms for k in arm.link_shapes]
        if goals is not None:
            gc, ga, _ = _body_poses(scene, _check_q(scene, goals, "goals"))
            for k, c, a, (l, w) in zip(link_shapes, gc[:n_links], ga[:n_links], self._sizes[:n_links]):
                pg.draw.polygon(surf, GOAL_COLOUR, self._pix(shapes.outline_at(k, c, a, l, w)), width=2)
        centers, angles, joints = _body_poses(scene, q)
        for i, k, c, a, (l, w) in zip(owner, link_shapes, centers[:n_links], angles[:n_links], self._sizes[:n_links]):
            poly = self._pix(shapes.outline_at(k, c, a, l, w))
            pg.draw.polygon(surf, ARM_COLOURS[i % len(ARM_COLOURS)], poly)
            pg.draw.polygon(surf, INK_COLOUR, poly, width=1)
        for p in self._pix(joints):
            pg.draw.circle(surf, INK_COLOUR, p, 3)
        if overlay is not None:
            self._draw_overlay(overlay, centers)
        if caption is not None:
            text = self._font.render(str(caption), True, INK_COLOUR, BACKGROUND_COLOUR)
            surf.blit(text, (8, self.height - text.get_height() - 6))
        if self.render_mode == "rgb_array":
            # Row-major RGB bytes are already (H, W, 3); 3x faster than surfarray + transpose.
            raw = np.frombuffer(pg.image.tobytes(surf, "RGB"), dtype=np.uint8)
            return raw.reshape(self.height, self.width, 3).copy()
        self._show()
        return None

    def _draw_overlay(self, ov: Overlay, centers: np.ndarray):
        pg, surf = self._pg, self._surface
        n = len(centers)
        if not (0 <= ov.body_a < n and 0 <= ov.body_b < n):
            raise ValueError(f"overlay bodies must be indices in [0, {n}), got {ov.body_a}, {ov.body_b}")
        env = np.asarray(ov.envelope, dtype=float)
        if env.ndim != 2 or env.shape[1] != 2 or len(env) < 3:
            raise ValueError(f"overlay.envelope must be a (K, 2) array with K >= 3, got {env.shape}")
        pg.draw.aalines(surf, ENVELOPE_COLOUR, True, self.world_to_pixel(env).tolist())
        a, b = self._pix(centers[[ov.body_a, ov.body_b]])
        pg.draw.line(surf, ENVELOPE_COLOUR, a, b, 1)
        names = self.scene.body_names()
        label = f"{names[ov.body_a]} / {names[ov.body_b]}  D-r = {ov.gap:.3f} m"
        if ov.exact is not None:
            label += f"  exact = {ov.exact:.3f} m"
        # An opaque box keeps the label readable over links.
        surf.blit(self._font.render(label, True, INK_COLOUR, BACKGROUND_COLOUR), (8, 6))

    def _show(self):
        pg = self._pg
        if self._window is None:
            try:
                pg.display.init()
                self._window = pg.display.set_mode((self.width, self.height))
            except pg.error as err:
                raise RuntimeError(f"render_mode='human' needs a display ({err}); use "
                                   "render_mode='rgb_array' or set SDL_VIDEODRIVER=dummy") from err
            pg.display.set_caption(self.title)
            self._clock = pg.time.Clock()
        self._window.blit(self._surface, (0, 0))
        pg.event.pump()  # keeps the OS from marking the window unresponsive
        pg.display.flip()
        self._clock.tick(self.fps)

    def close(self):
        """Close the window if one was opened; safe to call more than once."""
        if self._window is not None:
            self._pg.display.quit()
            self._window = self._clock = None


def write_video(frames: Iterable[np.ndarray], path, fps: float) -> int:
    """Write (H, W, 3) uint8 frames to an mp4 at ``path`` (libx264); returns the frame count.

    The parent folder is created; on an error the partial file is removed."""
    if isinstance(fps, bool) or not isinstance(fps, Real) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a finite number > 0 [frames/s], got {fps!r}")
    imageio = require("imageio", "render", "writing videos")
    require("imageio_ffmpeg", "render", "writing mp4 videos")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    count, shape, writer = 0, None, None
    try:
        for f in frames:
            f = np.asarray(f)
            if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 or (shape and f.shape != shape):
                raise ValueError(f"frame {count} must be a uint8 array of shape "
                                 f"{shape or '(H, W, 3)'}, got {f.dtype} {f.shape}")
            if writer is None:
                shape = f.shape
                writer = imageio.v2.get_writer(str(path), format="FFMPEG", mode="I", fps=fps,
                                               codec="libx264", macro_block_size=16)
            writer.append_data(f)
            count += 1
        if count == 0:
            raise ValueError("frames is empty: a video needs at least one frame")
    except BaseException:
        if writer is not None:
            writer.close()
        path.unlink(missing_ok=True)
        raise
    writer.close()
    return count


def render_trajectory(scene: Scene, qs, path, fps: float, goals=None,
                      captions: Sequence[str] | None = None,
                      overlays: Sequence[Overlay | None] | None = None,
                      width: int = 720, height: int = 480) -> int:
    """Render every row of qs (T, nq) [rad] and write them to an mp4; returns T.

    goals: (nq,) [rad] outlined in every frame; captions, overlays: per-frame, length T."""
    qs = np.asarray(qs, dtype=float)
    if qs.ndim != 2 or qs.shape[1] != scene.nq or len(qs) == 0:
        raise ValueError(f"qs must have shape (T, {scene.nq}) with T >= 1, got {qs.shape}")
    for name, seq in (("captions", captions), ("overlays", overlays)):
        if seq is not None and len(seq) != len(qs):
            raise ValueError(f"{name} must have one entry per frame ({len(qs)}), got {len(seq)}")
    renderer = Renderer(scene, "rgb_array", width, height, fps)
    frames = (renderer.frame(q, goals,
                             None if overlays is None else overlays[t],
                             None if captions is None else captions[t])
              for t, q in enumerate(qs))
    try:
        return write_video(frames, path, fps)
    finally:
        renderer.close()
