"""Stage cache on the real stages: hits, selective reruns, crashes, corruption and the lock."""
import json
import shutil
import subprocess
import sys

import pytest

from pipeline.cache import LockError, WorkspaceLock, read_manifest
from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct

from conftest import ROOT


def _inputs(scene):
    return RunInputs(image_dir=scene / "images", mask_dir=scene / "masks")


def _copy_ws(turntable_run, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(turntable_run[0], ws)
    return ws


def _mtimes(ws):
    return {s: (ws / s / "manifest.json").stat().st_mtime_ns for s in ("sfm", "rays")}


def test_second_run_is_all_cache_hits(turntable, turntable_run, tmp_path):
    ws = _copy_ws(turntable_run, tmp_path)
    before = _mtimes(ws)
    logs = []
    report = reconstruct(_inputs(turntable), ws, load_config("tiny"), until="rays", log=logs.append)
    assert report["stages"]["sfm"]["cached"] and report["stages"]["rays"]["cached"]
    assert any("[sfm] cached" in line for line in logs)
    assert _mtimes(ws) == before
    # figures survive a cache hit
    assert report["sfm"]["images_registered"] == 16
    saved = json.loads((ws / "report.json").read_text())
    assert saved["stages"]["rays"]["cached"] is True
    # a cached stage keeps what it cost when it was computed, in report.json and on the page
    first = turntable_run[1]["stages"]
    for name in ("sfm", "rays"):
        assert saved["stages"][name]["compute_seconds"] == pytest.approx(first[name]["seconds"], abs=2e-3), name
        assert saved["stages"][name]["peak_rss_mb"] == first[name]["peak_rss_mb"] is not None
        assert saved["stages"][name]["seconds"] < first[name]["seconds"]
    from pipeline.report_html import write_report_html

    page = write_report_html(ws).read_text()
    assert "cached (" in page and f"<td>{saved['stages']['rays']['compute_seconds']:.4g}</td>" in page
    # the keypoint refinement's own figures (stages/sfm/refine.py) are on the page
    kp = saved["sfm"]["refinement"]["keypoints"]
    assert 0 < kp["refined"] <= kp["observations"] - kp["references"]
    assert f"<td>keypoints refined</td><td>{kp['refined']} of {kp['observations'] - kp['references']}</td>" in page


def test_changed_rays_option_reruns_rays_only(turntable, turntable_run, tmp_path):
    ws = _copy_ws(turntable_run, tmp_path)
    before = _mtimes(ws)
    cfg = load_config("tiny", overrides=["rays.near_far_margin=0.3"])
    report = reconstruct(_inputs(turntable), ws, cfg, until="rays", log=lambda s: None)
    assert report["stages"]["sfm"]["cached"] is True
    assert report["stages"]["rays"]["cached"] is False
    after = _mtimes(ws)
    assert after["sfm"] == before["sfm"] and after["rays"] != before["rays"]
    assert read_manifest(ws / "rays")["config"]["near_far_margin"] == 0.3


def test_crash_inside_a_stage_leaves_no_partial_folder(turntable, turntable_run, tmp_path, monkeypatch):
    import stages.rays as rays

    ws = _copy_ws(turntable_run, tmp_path)
    shutil.rmtree(ws / "rays")
    real_run = rays.run

    def crashing(ctx):
        (ctx.out_dir / "rays_o.npy").write_bytes(b"half")  # partial output, then a crash
        raise RuntimeError("simulated crash in rays")

    monkeypatch.setattr(rays, "run", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        reconstruct(_inputs(turntable), ws, load_config("tiny"), until="rays", log=lambda s: None)
    assert not (ws / "rays").exists()
    assert not list(ws.glob(".tmp-*"))
    report = json.loads((ws / "report.json").read_text())
    assert report["status"] == "failed" and report["failed_stage"] == "rays"
    monkeypatch.setattr(rays, "run", real_run)
    report = reconstruct(_inputs(turntable), ws, load_config("tiny"), until="rays", log=lambda s: None)
    assert report["stages"]["sfm"]["cached"] and not report["stages"]["rays"]["cached"]
    assert read_manifest(ws / "rays") is not None


def test_corrupt_artifact_or_manifest_is_a_miss(turntable, turntable_run, tmp_path):
    ws = _copy_ws(turntable_run, tmp_path)
    (ws / "rays" / "cameras.json").write_text("[]")  # same folder, tampered content
    assert read_manifest(ws / "rays") is None
    (ws / "sfm" / "manifest.json").write_text("{not json")
    report = reconstruct(_inputs(turntable), ws, load_config("tiny"), until="rays", log=lambda s: None)
    assert not report["stages"]["sfm"]["cached"] and not report["stages"]["rays"]["cached"]


def test_second_concurrent_run_refuses(tmp_path):
    ws = tmp_path / "ws"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time\n"
        "from pipeline.cache import WorkspaceLock\n"
        "with WorkspaceLock(%r):\n    print('locked', flush=True); time.sleep(30)\n") % str(ws)],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(LockError, match=f"pid {holder.pid}.*another --out"):
            with WorkspaceLock(ws):
                pass
    finally:
        holder.kill()
        holder.wait()
    with WorkspaceLock(ws):  # released when the holder died
        pass


def test_cli_second_run_prints_cached(turntable, turntable_run, tmp_path):
    ws = _copy_ws(turntable_run, tmp_path)
    out = subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", str(turntable), "--out", str(ws),
                          "--preset", "tiny", "--until", "rays", "--truth", str(turntable / "transforms.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "[sfm] cached" in out.stdout and "[rays] cached" in out.stdout
    assert "pose error against truth" in out.stdout
