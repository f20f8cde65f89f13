"""The paper reproduction: `apf-envs paper` end to end (short), and the paper's claims (15 s)."""

import json

import numpy as np
import pytest

from apf_envs.cli import main
from apf_envs.paper import compare, metrics, run_method
from apf_envs.scene import paper_scene


def test_cli_writes_every_output(tmp_path, capsys):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--duration", "0.3"]) == 0
    for name in ("fig3.png", "fig4.png", "metrics.json", "trajectory.npz", "paper_apf.mp4"):
        assert (out / name).stat().st_size > 0
    import imageio.v2 as iio

    with iio.get_reader(out / "paper_apf.mp4") as reader:
        assert reader.get_meta_data()["fps"] == pytest.approx(100.0)
        assert sum(1 for _ in reader) == 31  # one frame per control instant
    report = json.loads((out / "metrics.json").read_text())
    assert [m["method"] for m in report["methods"]] == ["apf", "spheres", "none"]
    # mid-swing, a first-order scheme at 10 ms is a few mrad off; at the end it is not (below)
    assert report["reference_check"]["apf"]["final_q_max_abs_diff_rad"] < 1e-2
    traj = np.load(out / "trajectory.npz")
    assert traj["t"].shape == (31,)
    assert traj["apf/arm_1/tau"].shape == (31, 4)
    printed = capsys.readouterr().out
    assert "| proposed (eq. 10) | arm_0 |" in printed and "implicit vs reference" in printed


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["paper", "--duration", "-1"])
    assert "--duration must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["paper", "--sim-dt", "0.003", "--duration", "0.1", "--out", str(tmp_path)])
    assert "whole multiple" in capsys.readouterr().err


def test_paper_claims_full_run():
    """15 s of Section IV-B: the proposed shield converges with no overlap; no shield overlaps."""
    scene = paper_scene()
    proposed = metrics(scene, run_method(scene, "apf", duration=15.0))
    assert not proposed["overlap"]
    assert all(a["final_err"] < 0.01 for a in proposed["arms"])
    assert all(a["min_exact"] > 0 and a["min_gap"] > 0 for a in proposed["arms"])
    assert proposed["certificate"]["holds"] and proposed["certificate"]["min_margin_m"] >= 0
    # the implicit scheme enforces the certificate's premise: with the target fixed, L never rises
    run = run_method(scene, "apf", duration=4.0)
    assert np.all(np.diff(run["lyapunov"]) <= 1e-6 * np.maximum(run["lyapunov"][:-1], 1.0))
    rk4 = metrics(scene, run_method(scene, "apf", duration=4.0, integrator="rk4"))
    assert rk4["lyapunov_balance_error"] < 5e-5  # measured 9.7e-6 at sim_dt = 5 ms (15 s)
    none = metrics(scene, run_method(scene, None, duration=6.0))
    assert none["overlap"]


@pytest.fixture(scope="module")
def reference_run():
    return run_method(paper_scene(), "apf", duration=15.0, integrator="reference")


@pytest.mark.parametrize("integrator", ["implicit", "rk4"])
def test_compiled_schemes_match_reference_full_run(integrator, reference_run):
    """Each compiled scheme at its default step reaches the reference outcome over the paper's
    15 s (issue target: final configuration within 1e-3 rad, minimum clearance within 5 mm)."""
    run = run_method(paper_scene(), "apf", duration=15.0, integrator=integrator)
    diff = compare(run, reference_run)
    assert diff["final_q_max_abs_diff_rad"] < 1e-3
    assert diff["min_exact_clearance_diff_m"] < 5e-3
    assert np.min(reference_run["exact"]) > 0 and np.min(run["exact"]) > 0


def test_missing_extra_names_the_extra(monkeypatch, tmp_path):
    import sys

    from apf_envs._optional import MissingExtraError
    from apf_envs.paper import reproduce

    monkeypatch.setitem(sys.modules, "tqdm", None)  # makes `import tqdm` raise ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'apf-envs\[plot\]'"):
        reproduce(tmp_path, duration=0.01)
