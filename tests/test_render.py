"""pygame rendering (apf_envs.render): exact colours where bodies are, the world->pixel map,
the eq. (10) envelope overlay, input checks, human mode headless, and mp4 output."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # human mode without a display
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from apf_envs import _optional  # noqa: E402
from apf_envs.dynamics import forward_kinematics  # noqa: E402
from apf_envs.render import (  # noqa: E402
    ARM_COLOURS,
    GOAL_COLOUR,
    OBSTACLE_COLOUR,
    Renderer,
    envelope_points,
    nearest_overlay,
    render_trajectory,
    write_video,
)
from apf_envs.safe_distance import safe_distance  # noqa: E402
from apf_envs.safety import contact_distance, rectangle_corners, rectangle_distance  # noqa: E402
from apf_envs.scene import paper_scene  # noqa: E402

SCENE = paper_scene()
Q0 = SCENE.flat(SCENE.initial)
QG = SCENE.flat(SCENE.goals)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(SCENE)
    yield r
    r.close()


def _pixel(img, renderer, xy):
    x, y = np.rint(renderer.world_to_pixel(xy)).astype(int)
    return tuple(int(c) for c in img[y, x])


def _gaps(scene, q):
    """D - r and exact distance of every guarded pair, computed here from eq. (10) directly."""
    kins = [forward_kinematics(a, qi) for a, qi in zip(scene.arms, scene.split(q))]
    c = np.concatenate([k.centers for k in kins] + [np.reshape([o.center for o in scene.obstacles], (-1, 2))])
    phi = np.concatenate([k.angles for k in kins] + [np.array([o.angle for o in scene.obstacles])])
    s = scene.body_sizes()
    a, b = scene.pairs().T
    r = safe_distance(c[a], phi[a], s[a], c[b], phi[b], s[b], scene.eps, scene.delta)
    exact = rectangle_distance(c[a], phi[a], s[a], c[b], phi[b], s[b])
    return np.linalg.norm(c[b] - c[a], axis=-1) - r, exact


def test_palette_distinct_not_red_not_grey():
    cols = np.array(ARM_COLOURS)
    assert len(set(ARM_COLOURS)) == len(ARM_COLOURS) >= 6
    assert np.all(cols.max(axis=1) - cols.min(axis=1) > 40)  # saturated: not grey
    assert np.all(np.abs(cols - np.array(GOAL_COLOUR)).sum(axis=1) > 150)  # far from red


def test_frame_shape_dtype(renderer):
    img = renderer.frame(Q0)
    assert img.shape == (480, 720, 3) and img.dtype == np.uint8 and img.flags.c_contiguous


@pytest.mark.parametrize("q", [Q0, QG], ids=["initial", "goal"])
def test_link_centres_have_arm_colour(renderer, q):
    img = renderer.frame(q)
    for i, (arm, qi) in enumerate(zip(SCENE.arms, SCENE.split(q))):
        for j, centre in enumerate(forward_kinematics(arm, qi).centers):
            assert _pixel(img, renderer, centre) == ARM_COLOURS[i], f"arm {i} link {j}"


def test_goal_outlines_under_links(renderer):
    img = renderer.frame(Q0, goals=QG)
    assert np.any(np.all(img == GOAL_COLOUR, axis=-1))
    plain = renderer.frame(Q0)
    assert not np.any(np.all(plain == GOAL_COLOUR, axis=-1))
    for i, (arm, qi) in enumerate(zip(SCENE.arms, SCENE.split(Q0))):
        centre = forward_kinematics(arm, qi).centers[0]
        assert _pixel(img, renderer, centre) == ARM_COLOURS[i]
        # Link 0 is at the same place in both, so an outline drawn on top would show red here.
        arm_px = np.all(plain == ARM_COLOURS[i], axis=-1)
        np.testing.assert_array_equal(np.all(img == ARM_COLOURS[i], axis=-1), arm_px)


def test_wall_colour(renderer):
    img = renderer.frame(Q0)
    assert _pixel(img, renderer, (0.0, 0.0)) == OBSTACLE_COLOUR
    assert _pixel(img, renderer, (0.0, 0.5)) != OBSTACLE_COLOUR  # above the 5 cm wall


def test_world_to_pixel(renderer):
    for o in SCENE.obstacles:
        px = renderer.world_to_pixel(rectangle_corners(np.array(o.center), o.angle, (o.length, o.width)))
        assert np.all((px >= 0) & (px <= [719, 479]))
    o, ex, ey = renderer.world_to_pixel(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    dx, dy = ex - o, ey - o
    assert dx[0] > 0 and dx[1] == 0 and dy[0] == 0 and dy[1] < 0  # y flipped
    assert dx[0] == pytest.approx(-dy[1], rel=1e-12)
    # The whole reachable workspace fits: arm tips stretched out sideways.
    for arm in SCENE.arms:
        for s in (-1, 1):
            p = renderer.world_to_pixel(np.asarray(arm.base) + [s * sum(arm.lengths), 0.0])
            assert 0 <= p[0] <= 720


def test_nearest_overlay_argmin_and_drawn(renderer):
    gap, exact = _gaps(SCENE, Q0)
    ov = nearest_overlay(SCENE, Q0, gap, exact)
    k = int(np.argmin(gap))
    assert (ov.body_a, ov.body_b) == tuple(SCENE.pairs()[k])
    assert ov.gap == gap[k] and ov.exact == exact[k] and ov.envelope.shape == (96, 2)
    # A planted minimum elsewhere is the one picked.
    planted = gap.copy()
    planted[3] = -1.0
    ov3 = nearest_overlay(SCENE, Q0, planted)
    assert (ov3.body_a, ov3.body_b) == tuple(SCENE.pairs()[3]) and ov3.exact is None
    plain = renderer.frame(Q0)
    drawn = renderer.frame(Q0, overlay=ov)
    assert np.count_nonzero(np.any(plain != drawn, axis=-1)) > 100
    with pytest.raises(ValueError, match=r"gap must have shape \(44,\)"):
        nearest_overlay(SCENE, Q0, gap[:-1])


def test_envelope_is_eq10_locus_and_conservative():
    rng = np.random.default_rng(0)
    for _ in range(20):
        ca = rng.uniform(-1, 1, 2)
        pa, pb = rng.uniform(-np.pi, np.pi, 2)
        sa = np.array([rng.uniform(0.3, 1.5), rng.uniform(0.05, 0.2)])
        sb = np.array([rng.uniform(0.3, 1.5), rng.uniform(0.05, 0.2)])
        env = envelope_points(SCENE, ca, pa, sa, pb, sb, n=64)
        radius = np.linalg.norm(env - ca, axis=-1)
        # Each point is at D = r for b's centre placed there (eq. (10), evaluated point by point).
        r = np.array([safe_distance(ca, pa, sa, p, pb, sb, SCENE.eps, SCENE.delta) for p in env])
        np.testing.assert_allclose(radius, r, rtol=0, atol=1e-12)
        theta = np.arctan2(*(env - ca).T[::-1])
        assert np.all(np.diff(np.unwrap(theta)) > 0)  # goes once round, counter-clockwise
        assert np.all(radius >= contact_distance(pa, sa, pb, sb, theta) - 1e-12)
        assert np.all(rectangle_distance(ca, pa, sa, env, pb, sb) >= -1e-9)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"render_mode": "window"}, r"render_mode must be one of \('rgb_array', 'human'\)"),
        ({"width": 10}, r"width must be an integer >= 16"),
        ({"height": 480.0}, r"height must be an integer >= 16"),
        ({"fps": 0}, r"fps must be a finite number > 0"),
    ],
)
def test_bad_constructor_args(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Renderer(SCENE, **kwargs)


def test_bad_q(renderer):
    with pytest.raises(ValueError, match=r"q must be a finite flat array of shape \(8,\).*got shape \(7,\)"):
        renderer.frame(Q0[:-1])
    bad = Q0.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match=r"shape \(8,\).*non-finite"):
        renderer.frame(bad)
    with pytest.raises(ValueError, match=r"goals must be .*shape \(8,\)"):
        renderer.frame(Q0, goals=QG[None])
    ov = nearest_overlay(SCENE, Q0, _gaps(SCENE, Q0)[0])
    with pytest.raises(ValueError, match=r"overlay bodies must be indices in \[0, 11\)"):  # 8 links, 3 obstacles
        renderer.frame(Q0, overlay=ov._replace(body_b=11))


def test_human_mode_headless():
    r = Renderer(SCENE, render_mode="human", fps=1000.0)
    assert r.frame(Q0, goals=QG, caption="t = 0.00 s") is None
    assert r.frame(QG) is None
    r.close()
    r.close()


def test_write_video_and_trajectory(tmp_path, renderer):
    frames = [renderer.frame(Q0 + 0.05 * t) for t in range(12)]
    path = tmp_path / "sub" / "x.mp4"
    assert write_video(iter(frames), path, fps=10) == 12
    reader = imageio.v2.get_reader(str(path))
    back = [f for f in reader]
    reader.close()
    assert len(back) == 12 and back[0].shape == (480, 720, 3)
    # Lossy, but a drawn scene survives: mean error of a few grey levels.
    assert np.abs(back[0].astype(float) - frames[0]).mean() < 5.0

    qs = Q0 + np.linspace(0, 1, 12)[:, None] * (QG - Q0)
    gap = _gaps(SCENE, qs[5])[0]
    overlays = [None] * 12
    overlays[5] = nearest_overlay(SCENE, qs[5], gap)
    out = tmp_path / "traj.mp4"
    n = render_trajectory(SCENE, qs, out, fps=10, goals=QG,
                          captions=[f"t = {t / 10:.2f} s" for t in range(12)], overlays=overlays)
    assert n == 12 and out.stat().st_size > 0
    with pytest.raises(ValueError, match="captions must have one entry per frame"):
        render_trajectory(SCENE, qs, out, fps=10, captions=["x"])


def test_write_video_bad_input(tmp_path):
    path = tmp_path / "empty.mp4"
    with pytest.raises(ValueError, match="frames is empty"):
        write_video(iter([]), path, fps=10)
    assert not path.exists()
    with pytest.raises(ValueError, match="fps must be a finite number > 0"):
        write_video([np.zeros((16, 16, 3), np.uint8)], path, fps=0)
    good = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match=r"frame 1 must be a uint8 array of shape \(32, 32, 3\)"):
        write_video([good, np.zeros((32, 16, 3), np.uint8)], path, fps=10)
    assert not path.exists()  # the partial file is removed


def test_missing_pygame_names_extra(monkeypatch):
    real = _optional.importlib.import_module

    def fake(name, *args):
        if name == "pygame":
            raise ImportError("No module named 'pygame'")
        return real(name, *args)

    monkeypatch.setattr(_optional.importlib, "import_module", fake)
    with pytest.raises(_optional.MissingExtraError, match=r"apf-envs\[render\]"):
        Renderer(SCENE)

