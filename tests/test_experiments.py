"""The experiment runner (quick mode), the NEES and the simulated regrasp."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest
from conftest import matrix_to_rotvec, rotvec_to_matrix

from jaxneedle import experiments
from jaxneedle.regrasp import LARGE_NEEDLE_DRIVER, simulate_grasp

RADIUS, ARC = 5.4e-3, 3 * np.pi / 4
POSE = np.array([2.5e-3, 0.5e-3, 0.07, 0.4, -2.0, 0.9])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    return out, experiments.reproduce(out, quick=True, progress=False)


def _numbers(cell: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+|-?\d+", cell)]


def test_quick_reproduce_writes_parsable_finite_results(quick_run):
    out, summary = quick_run
    for name in ("results.md", "results.json"):
        assert (out / name).is_file()
    for name in summary["files"]:
        assert (out / name).is_file()
    cfg = experiments.QUICK
    md = (out / "results.md").read_text(encoding="utf-8")
    table = experiments.parse_markdown_table(md)
    assert table[0][0] == "Observation"
    assert len(table[0]) == 1 + 2 * len(cfg.sigmas_px)
    assert [row[0] for row in table[1:]] == list(cfg.models)
    for row in table[1:]:
        for cell in row[1:]:
            mean, std = _numbers(cell)[:2]  # ours first; the paper's in brackets
            assert math.isfinite(mean) and mean >= 0 and std >= 0
    data = json.loads((out / "results.json").read_text(encoding="utf-8"))
    for motion in cfg.motions:
        for model in cfg.models:
            for sigma in cfg.sigmas_px:
                cell = data["table1"][motion][model][str(sigma)]
                for key in ("pos_mm_mean", "ori_deg_mean", "ratio_pos", "ratio_ori"):
                    assert math.isfinite(cell[key]), (model, key)
                # No estimator beats the Cramér–Rao bound by much (finite trials).
                assert cell["ratio_pos"] > 0.3 and cell["ratio_ori"] > 0.3
                assert cell["pcrb_pos_mm"] > 0 and cell["pcrb_ori_deg"] > 0
                assert len(cell["pos_mm_trials"]) == cfg.num_trials
                for key in ("ratio_pos", "ratio_ori", "nees_mean"):
                    lo, hi = cell[f"{key}_ci90"]
                    assert lo <= cell[key] <= hi, (model, key)
    assert set(data["regrasp"]) == {str(s) for s in cfg.regrasp_sigmas_px}
    for v in data["regrasp"].values():
        assert 0.0 <= v["success_rate_pct"] <= 100.0 and v["trials"] == cfg.regrasp_trials
    assert set(summary["targets"]) == set(data["targets"])
    assert "targets met" in summary["summary_line"]
    unchecked = [k for k, v in summary["targets"].items() if v is None]
    if unchecked:  # QUICK has one model pair only: the ordering targets are not checked
        assert f"({len(unchecked)} not checked in this configuration)" in summary["summary_line"]
    assert "90 % bootstrap intervals" in md


def test_bootstrap_interval_of_a_ratio_covers_and_narrows():
    ci = experiments._bootstrap_ratio_ci90
    assert ci(np.full(10, 3.0), np.full(10, 2.0)) == [1.5, 1.5]  # identical trials
    rng = np.random.default_rng(5)
    widths, covered = {}, 0
    for k in (10, 160):
        num = rng.normal(1.0, 0.3, k)
        lo, hi = ci(num, np.ones(k))
        assert lo <= num.mean() <= hi
        widths[k] = hi - lo
    assert 2.5 < widths[10] / widths[160] < 6.0  # about sqrt(16) = 4
    for _ in range(200):  # coverage of the true ratio 1.0 by the nominal 90 % interval
        lo, hi = ci(rng.normal(1.0, 0.3, 20), np.ones(20))
        covered += lo <= 1.0 <= hi
    assert 0.78 <= covered / 200 <= 0.97


def test_paper_tables_transcribed():
    # Spot checks against the paper's Table I and Table II.
    assert experiments.PAPER_TABLE1["static"]["2pt+em"][1.0] == (0.84, 0.05, 0.12, 0.01)
    assert experiments.PAPER_TABLE1["moving"]["nccs"][0.5] == (15.85, 1.37, 2.67, 0.16)
    assert experiments.PAPER_TABLE2[2.0] == 80.0
    for table in experiments.PAPER_TABLE1.values():
        assert set(table) == set(experiments.PAPER_MODELS)


def test_nees_of_calibrated_gaussian_errors_is_six():
    rng = np.random.default_rng(0)
    t = 4000
    a = rng.normal(size=(6, 6)) * np.array([1e-4] * 3 + [1e-2] * 3)[:, None]
    cov = a @ a.T + np.diag([1e-9] * 3 + [1e-5] * 3)
    err = rng.multivariate_normal(np.zeros(6), cov, size=t)
    gt = np.tile(POSE, (t, 1))
    est = gt.copy()
    est[:, :3] = gt[:, :3] - err[:, :3]
    r_gt = rotvec_to_matrix(POSE[3:])
    for i in range(t):  # R_gt = exp(e) R_est  =>  R_est = exp(-e) R_gt
        est[i, 3:] = matrix_to_rotvec(rotvec_to_matrix(-err[i, 3:]) @ r_gt)
    values = experiments.nees(est, np.broadcast_to(cov, (t, 6, 6)), gt)
    # chi^2_6: mean 6, std of the mean sqrt(12 / t) ~ 0.055.
    assert abs(values.mean() - 6.0) < 0.25
    # A covariance 4x too small quadruples it; a singular one is undefined.
    assert abs(experiments.nees(est[:500], np.broadcast_to(cov / 4, (500, 6, 6)), gt[:500]).mean()
               / values[:500].mean() - 4.0) < 1e-6  # fmt: skip
    assert np.isnan(experiments.nees(est[:1], np.zeros((1, 6, 6)), gt[:1])).all()


def _shifted(pose, d_world):
    out = pose.copy()
    out[:3] += d_world
    return out


def _grasp_frame(pose, fraction=0.75):
    rot = rotvec_to_matrix(pose[3:])
    phi = fraction * ARC
    radial = rot @ np.array([np.cos(phi), np.sin(phi), 0.0])
    tangent = rot @ np.array([-np.sin(phi), np.cos(phi), 0.0])
    return radial, tangent, rot[:, 2]


def test_regrasp_tolerances_follow_the_jaw_geometry():
    jaw = LARGE_NEEDLE_DRIVER
    assert jaw.radial_tolerance_m == pytest.approx(1.3e-3)
    assert jaw.axial_tolerance_m == pytest.approx(4.3e-3)
    radial, tangent, normal = _grasp_frame(POSE)
    ok = simulate_grasp(POSE, POSE, RADIUS, ARC)
    assert ok.success and abs(ok.radial_offset_m) < 1e-9 and ok.tilt_deg < 1e-3
    assert ok.arc_angle_rad == pytest.approx(0.75 * ARC, abs=1e-6)
    # An estimate displaced by d has the true wire at -d relative to the plan.
    for d, expect in ((1.2e-3, True), (1.4e-3, False), (-1.25e-3, True), (-1.35e-3, False)):
        out = simulate_grasp(_shifted(POSE, d * radial), POSE, RADIUS, ARC)
        assert out.success is expect, d
        assert out.radial_offset_m == pytest.approx(-d, abs=1e-8)
    for d, expect in ((4.2e-3, True), (4.4e-3, False)):
        out = simulate_grasp(_shifted(POSE, d * normal), POSE, RADIUS, ARC)
        assert out.success is expect, d
    # Sliding along the wire does not matter (the jaws still close on it).
    assert simulate_grasp(_shifted(POSE, 1.5e-3 * tangent), POSE, RADIUS, ARC).success


def test_regrasp_fails_off_the_needle_and_when_tilted():
    rot = rotvec_to_matrix(POSE[3:])
    # Rolled by a quarter turn about the normal: the planned point is past the tip.
    rolled = POSE.copy()
    rolled[3:] = matrix_to_rotvec(rot @ rotvec_to_matrix(np.array([0, 0, np.pi / 2])))
    assert not simulate_grasp(rolled, POSE, RADIUS, ARC).success
    # Tilted about the planned radial direction by 40 deg about the grasp point.
    radial, _, _ = _grasp_frame(POSE)
    tilt = rotvec_to_matrix(np.radians(40.0) * radial)
    tilted = POSE.copy()
    point = POSE[:3] + RADIUS * radial
    tilted[:3] = point + tilt @ (POSE[:3] - point)
    tilted[3:] = matrix_to_rotvec(tilt @ rot)
    out = simulate_grasp(tilted, POSE, RADIUS, ARC)
    assert not out.success and out.tilt_deg == pytest.approx(40.0, abs=0.5)
    with pytest.raises(ValueError, match="est_pose"):
        simulate_grasp(np.zeros(5), POSE, RADIUS, ARC)


def test_parse_markdown_table():
    text = "x\n| a | b |\n|---|---|\n| 1 | 2 ± 3 |\n\nafter"
    assert experiments.parse_markdown_table(text) == [["a", "b"], ["1", "2 ± 3"]]


def test_table_rows_map_to_presets_and_detection_images():
    assert experiments.row_model("nccs") == ("nccs", "keypoints")
    assert experiments.row_model("nccs-seg") == ("nccs", "segmentation")
    assert experiments.row_model("2pt+em") == ("2pt+em", None)
    assert "nccs-seg" in experiments.FULL.models
    with pytest.raises(ValueError, match="models"):
        experiments.ExperimentConfig(models=("2pt+em", "no-such-model"))


def test_plots_are_written_atomically(tmp_path, monkeypatch):
    """The figures go through a temporary file and os.replace: a failing savefig leaves
    neither a partial PNG nor a temporary file behind."""
    pytest.importorskip("matplotlib")
    import matplotlib.figure

    cfg = dataclasses.replace(
        experiments.QUICK, models=("2pt+em",), sigmas_px=(1.0,), motions=("moving",)
    )
    per_frame = {
        f"{kind}_{name}_per_frame": [1.0, 0.5, 0.4]
        for kind in ("rmse", "pcrb")
        for name in ("pos_mm", "ori_deg")
    }
    stats = {"pos_mm_mean": 1.0, "pos_mm_std": 0.1, "ori_deg_mean": 2.0, "ori_deg_std": 0.2}
    cells = {"moving": {"2pt+em": {"1.0": {**stats, **per_frame}}}}
    regrasp = {"1.0": {"sigma_px": 1.0, "success_rate_pct": 90.0, "paper_pct": 80.0}}
    files = experiments._plots(cfg, cells, regrasp, tmp_path)
    assert files == ["table1.png", "pcrb.png", "regrasp.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(files)
    for name in files:
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")

    def half_savefig(self, fh, **kwargs):
        fh.write(b"\x89PNG partial")
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_savefig)
    broken = tmp_path / "broken"
    # an OSError without a file name: the error names the plot being written
    with pytest.raises(ValueError, match=r"^path: cannot write .*table1\.png.* \(disk full\)"):
        experiments._plots(cfg, cells, regrasp, broken)
    assert list(broken.iterdir()) == []


def test_config_errors_name_the_cli_option():
    with pytest.raises(
        ValueError, match=r"^num_frames: .*burn_in=10 .*\(CLI: --frames 11 or more\), got 5$"
    ):
        dataclasses.replace(experiments.QUICK, num_frames=5)
    with pytest.raises(ValueError, match=r"^num_trials: .*\(CLI: --trials\), got 1$"):
        dataclasses.replace(experiments.QUICK, num_trials=1)
