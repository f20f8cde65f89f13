"""`apf-envs video`: one episode of an agent, written frame by frame to an mp4."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import imageio.v2 as iio  # noqa: E402
import pytest  # noqa: E402

from apf_envs.cli import main  # noqa: E402
from apf_envs.video import record_episode  # noqa: E402


def _frames(path):
    with iio.get_reader(path) as reader:
        return reader.get_meta_data()["fps"], [f.shape for f in reader]


def test_video_command_writes_the_episode(tmp_path, capsys):
    out = tmp_path / "paper.mp4"
    assert main(["video", "--scene", "paper", "--agent", "pd", "--out", str(out), "--max-cycles", "20"]) == 0
    fps, shapes = _frames(out)
    assert fps == pytest.approx(100.0) and len(shapes) == 21 and shapes[0] == (480, 720, 3)
    printed = capsys.readouterr().out
    assert "21 frames" in printed and "episode truncated" in printed and "max cost 0" in printed


def test_record_episode_random_agent_other_shield(tmp_path):
    summary = record_episode(tmp_path / "r.mp4", agent="random", seed=3, task="random", shield="spheres",
                             max_cycles=15)
    assert summary["frames"] == 16 and summary["end"] == "truncated" and summary["max_cost"] == 0
    assert summary["min_exact_clearance"] > 0 and summary["min_clearance"] >= summary["min_certified_floor"]
    assert len(_frames(tmp_path / "r.mp4")[1]) == 16


def test_video_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["video", "--scene", "kitchen", "--out", str(tmp_path / "x.mp4")])
    assert "scene must be" in capsys.readouterr().err
    with pytest.raises(ValueError, match="agent must be one of"):
        record_episode(tmp_path / "x.mp4", agent="expert")
