"""`python -m pipeline batch`: many folders, each its own workspace, on a local two-worker Ray cluster
(a worker killed mid-task included) and serially, with the same meshes either way."""
from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.batch import run_batch, workspace_names
from scenes.synth import SynthOptions, render_scene


@pytest.fixture(scope="module")
def shelf(tmp_path_factory) -> list[Path]:
    """Two small parts with their cameras (transforms.json in each folder), the second at another seed."""
    root = tmp_path_factory.mktemp("shelf")
    return [render_scene("turntable", root / f"part{i}", SynthOptions(views=10, width=160, height=120, seed=i),
                         progress=False) for i in range(2)]


@pytest.fixture(scope="module")
def serial(shelf, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return out, run_batch(shelf, out, "tiny", use_ray=False, log=lambda s: None)


def _mesh_bytes(out: Path, name: str) -> bytes:
    return (out / name / "mesh" / "mesh.ply").read_bytes()


def _same_mesh(a: Path, b: Path, name: str) -> bool:
    """The same faces, and vertices that agree to 1e-9 of the diagonal: the levelling frame (an SVD of
    the triangulated markers) can differ in its last bit between two runs in one process."""
    import numpy as np

    from pipeline.evaluate import load_geometry

    (va, fa), (vb, fb) = (load_geometry(x / name / "mesh" / "mesh.ply") for x in (a, b))
    if va.shape != vb.shape or not np.array_equal(fa, fb):
        return False
    return float(np.abs(va - vb).max()) <= 1e-9 * float(np.linalg.norm(np.ptp(va, axis=0)))


def test_workspace_names_follow_the_folders_and_stay_unique():
    assert workspace_names([Path("/a/scan/images"), Path("/b/scan"), Path("/c/bolt"), Path("/d/scan")]) == \
        ["scan", "scan_2", "bolt", "scan_3"]


def test_serial_batch_reconstructs_every_folder_into_its_own_workspace(serial, shelf):
    out, res = serial
    assert res["engine"] == "serial" and [r["status"] for r in res["folders"]] == ["ok", "ok"]
    assert json.loads((out / "batch.json").read_text())["folders"] == res["folders"]
    for f in shelf:
        report = json.loads((out / f.name / "report.json").read_text())
        assert report["mesh"]["watertight"] and report["sfm"]["pose_source"] != "sfm"  # its transforms.json
    assert _mesh_bytes(out, "part0") != _mesh_bytes(out, "part1")


@pytest.mark.slow  # 15-30 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_without_ray_installed_the_batch_runs_serially_with_the_same_meshes(serial, shelf, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as if it were not installed
    said = []
    res = run_batch(shelf, tmp_path, "tiny", use_ray=True, log=said.append)
    assert res["engine"] == "serial" and any("Ray is not installed" in s for s in said)
    for f in shelf:
        assert _same_mesh(tmp_path, serial[0], f.name), f.name


def test_a_bad_folder_is_a_failed_row_not_the_end_of_the_batch(shelf, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    res = run_batch([empty], tmp_path / "out", "tiny", use_ray=False, log=lambda s: None)
    row = res["folders"][0]
    assert row["status"] == "failed" and ("empty" in row["error"] or "photo" in row["error"].lower()), row


def test_ray_batch_survives_a_killed_worker_and_gives_the_serial_meshes(serial, shelf, tmp_path):
    """Two workers, two folders; once one folder's sfm stage has finished, the worker running a folder is
    killed (SIGKILL). Ray retries that folder, which resumes from its cache; both meshes are the serial
    run's (same faces, vertices to 1e-9 of the diagonal), and no stage left a temporary file behind."""
    ray = pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "ray"
    killed = []

    def kill_one():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            if any((out / f.name / "sfm" / "manifest.json").exists() for f in shelf):
                for p in psutil.process_iter(["pid", "cmdline"]):
                    if "ray::reconstruct_folder" in " ".join(p.info["cmdline"] or []):
                        p.kill()
                        killed.append(p.info["pid"])
                        return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one, daemon=True)
    killer.start()
    res = run_batch(shelf, out, "tiny", use_ray=True, workers=2, log=lambda s: None)
    killer.join(timeout=5)
    assert not ray.is_initialized()  # the batch shut down the instance it started
    assert killed, "no running task was found to kill"
    assert res["engine"] == "ray" and [r["status"] for r in res["folders"]] == ["ok", "ok"], res
    assert any(r["pid"] not in killed for r in res["folders"])
    for f in shelf:
        assert _same_mesh(out, serial[0], f.name), f.name
    assert not [p for p in out.rglob("*") if p.name.endswith((".tmp", ".partial"))]


@pytest.mark.slow  # ~25 s beside the fixture: a local Ray cluster started for one scene (make test-all)
def test_depth_views_on_two_ray_workers_match_the_in_process_ones(posed_full_run, tmp_path):
    """depth.ray_workers=2: each view rendered and refined by one of two Ray actors (a local Ray
    instance), written by the stage in view order: the same depth maps as the stage's own loop."""
    import shutil

    import numpy as np

    from conftest import POSED_FULL_SETS
    from pipeline.config import load_config
    from pipeline.runner import reconstruct

    base, run, _ = posed_full_run
    ws = tmp_path / "ws"
    shutil.copytree(base, ws)
    for stage in ("depth", "fuse", "mesh"):
        shutil.rmtree(ws / stage)
    logs = []
    report = reconstruct(run, ws, load_config("tiny", overrides=POSED_FULL_SETS + ["depth.ray_workers=2"]),
                         until="depth", log=logs.append)
    assert any("on 2 Ray workers" in line for line in logs), logs
    ours = json.loads((ws / "depth" / "views.json").read_text())["views"]
    theirs = json.loads((base / "depth" / "views.json").read_text())["views"]
    assert [v["name"] for v in ours] == [v["name"] for v in theirs] and len(ours) > 1
    for v in theirs:
        with np.load(base / "depth" / f"{v['name']}.npz") as a, np.load(ws / "depth" / f"{v['name']}.npz") as b:
            assert sorted(a.files) == sorted(b.files)
            za, zb = a["z_depth"], b["z_depth"]
            assert ((za > 0) == (zb > 0)).mean() > 0.999
            both = (za > 0) & (zb > 0)
            assert np.abs(za[both] - zb[both]).max() < 1e-4 * float(za[both].max()), v["name"]
    assert report["depth"]["views"] == len(theirs)
