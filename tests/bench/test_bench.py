"""The benchmark's own computations on cases with known answers: the stereo baseline's depth on an
exact disparity, the Pareto front, and the report it writes. (The error metrics themselves, a mesh
against itself = 0, a plane shifted by d = d, poses after a random Sim(3) = 0, are in tests/pipeline/test_evaluate.py, tests/vision/test_alignment.py and
test_geometry.py; the bench uses those same functions.)"""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.classical import choose_partner, stereo_z_depth
from bench.report import pareto_front, write_benchmarks

H, W, F = 120, 160, 200.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def _texture(h, w, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 255, (h, w)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 1.2)
    t = (t - t.min()) / (t.max() - t.min()) * 255
    return np.repeat(t.astype(np.uint8)[..., None], 3, -1)


@pytest.mark.parametrize("direction", ["right", "left", "down"])
def test_stereo_depth_of_a_fronto_parallel_plane(direction):
    """A plane at z = 2 seen by a pair 0.16 apart: the disparity is exactly 16 px, so the second image is
    the first shifted by 16 px. Horizontal, mirrored (partner on the left) and vertical pairs all give
    z = 2 on the pixels both cameras see."""
    z_true, baseline = 2.0, 0.16
    d = int(F * baseline / z_true)
    tex = _texture(H + 2 * d, W + 2 * d)
    img_i = tex[d:d + H, d:d + W]
    c2w_j = np.eye(4)
    if direction == "right":
        c2w_j[0, 3] = baseline
        img_j = tex[d:d + H, 2 * d:2 * d + W]
    elif direction == "left":
        c2w_j[0, 3] = -baseline
        img_j = tex[d:d + H, 0:W]
    else:
        c2w_j[1, 3] = baseline
        img_j = tex[2 * d:2 * d + H, d:d + W]
    z = stereo_z_depth(np.ascontiguousarray(img_i), np.ascontiguousarray(img_j), K, K, np.eye(4), c2w_j, (1.0, 4.0))
    ok = z > 0
    assert ok.mean() > 0.5, ok.mean()
    assert np.median(np.abs(z[ok] - z_true)) < 0.01 * z_true
    assert np.percentile(np.abs(z[ok] - z_true), 90) < 0.04 * z_true


def test_partner_is_a_neighbour_with_a_moderate_angle():
    from vision.geometry import look_at

    cams = [{"c2w": look_at([2 * np.cos(a), 2 * np.sin(a), 0.3], [0, 0, 0])}
            for a in np.radians([0, 3, 12, 40, 180])]
    assert choose_partner(0, cams) == 2  # 3 deg is too little baseline, 40 deg too much for matching
    assert choose_partner(4, cams) is None


def test_pareto_front():
    pts = [(10, 5.0), (20, 3.0), (15, 6.0), (30, 3.0), (5, 9.0), (40, 1.0), (None, 0.1)]
    assert sorted(pareto_front(pts)) == [0, 1, 4, 5]


def test_benchmarks_page_lists_every_run_with_its_ratios(tmp_path):
    """The page is generated from results only: every job appears, a failed one with its error."""
    row = {"scene": "synthetic", "preset": "balanced", "list": "standard", "status": "ok",
           "stage_seconds": {"sfm": 1.0, "rays": 1.0, "nerf": 30.0, "depth": 5.0, "fuse": 1.0, "mesh": 1.0},
           "seconds_to_mesh_after_rays": 37.0, "nerf_train_seconds": 30.0, "psnr_heldout_db": 35.0,
           "chamfer": 0.002, "chamfer_rel_diagonal": 0.01, "fscore": 0.7, "nerf_param_mb": 10.0, "peak_rss_mb": 900}
    res = {"list": "standard", "machine": {"cpu": "test cpu", "cores": 2}, "warmup": {}, "runs": [
        dict(row, method="ours", budget_s=30),
        dict(row, method="fixed", budget_s=30, psnr_heldout_db=30.0, chamfer=0.004, nerf_param_mb=40.0),
        {"scene": "synthetic", "preset": "balanced", "list": "standard", "method": "nerfacto", "budget_s": 30,
         "status": "failed", "error": "RuntimeError: ns-train exited 1"}]}
    page = write_benchmarks(res, tmp_path / "B.md").read_text()
    assert "| ours | 30 |" in page and "| fixed | 30 |" in page and "failed: RuntimeError: ns-train exited 1" in page
    assert "ours 30 s vs fixed 30 s: PSNR +5.00 dB, Chamfer ×0.50" in page
    assert "parameters ×0.25" in page and "test cpu, 2 cores" in page


def test_quick_list_never_touches_the_standard_results(tmp_path, monkeypatch):
    """`make bench-quick --fresh` during development must leave BENCHMARKS.md, bench/results.json and the
    standard list's workspaces alone."""

    import bench.registry as registry
    import bench.run as br

    for module in (registry, br):  # run.py holds its own names of the registry's paths
        monkeypatch.setattr(module, "RESULTS", tmp_path / "results.json", raising=module is registry)
        monkeypatch.setattr(module, "QUICK", tmp_path / "quick", raising=module is registry)
        monkeypatch.setattr(module, "WORK", tmp_path / "runs", raising=module is registry)
    standard = {"list": "standard", "runs": [{"scene": "fountain", "method": "ours", "preset": "balanced",
                                              "budget_s": 30, "status": "ok", "list": "standard"}]}
    br.RESULTS.write_text(json.dumps(standard))
    (br.WORK / "fountain" / "ours-balanced").mkdir(parents=True)
    (br.WORK / "synthetic-quick" / "ours-balanced").mkdir(parents=True)
    # the harness's bookkeeping under test, not the jobs: each job "runs" instantly
    import bench.report

    monkeypatch.setitem(registry.LISTS, "quick", [registry.J("synthetic-quick", "ours", 10)])
    monkeypatch.setattr(br, "run_job_isolated", lambda job: {"psnr_heldout_db": 30.0})
    monkeypatch.setattr(br, "warmup", lambda: {})
    pages = []
    monkeypatch.setattr(bench.report, "write_benchmarks", lambda res, page: pages.append(page))
    br.main(["--list", "quick", "--fresh"])
    assert json.loads(br.RESULTS.read_text()) == standard
    assert (br.WORK / "fountain" / "ours-balanced").is_dir()
    assert not (br.WORK / "synthetic-quick" / "ours-balanced").exists()
    quick = json.loads((tmp_path / "quick" / "results.json").read_text())
    assert [(r["scene"], r["psnr_heldout_db"]) for r in quick["runs"]] == [("synthetic-quick", 30.0)]
    assert pages == [tmp_path / "quick" / "BENCHMARKS.md"] and registry.outputs("standard")[1].name == "BENCHMARKS.md"


def test_rows_measured_on_a_slower_machine_are_flagged():
    from bench.report import _measured_when
    from bench.run import speed_probe

    assert 0 < speed_probe() < 30
    rows = [{"status": "ok", "speed_probe_s": 0.20, "finished_at": "2026-12-13 14:00"},
            {"status": "ok", "speed_probe_s": 0.41, "finished_at": "2026-12-13 16:00"},
            {"status": "ok"}]
    text = _measured_when(rows)
    assert "2026-12-13 14:00 to 2026-12-13 16:00" in text and "×2.05" in text and "1 rows come from runs" in text
    assert "varied" not in _measured_when(rows[:1])
