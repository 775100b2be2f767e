"""Faults: Ctrl-C / SIGTERM / a crash in any stage, a full disk, a corrupt cache: finished stages stay
cached, no partial artifact is left, and the rerun ends with the uninterrupted run's mesh.
(Also in test_cache.py: a crash in `rays`, a tampered artifact or manifest, a second concurrent run.)"""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cache import read_manifest
from pipeline.config import load_config
from pipeline.evaluate import load_geometry
from pipeline.runner import StageError, reconstruct
from tests.conftest import POSED_FULL_SETS, ROOT

LATER = ["mvs", "nerf", "depth", "fuse", "mesh"]


def _fresh_copy(posed_full_run, tmp_path, drop_from: str) -> Path:
    ws = tmp_path / "ws"
    shutil.copytree(posed_full_run[0], ws)
    for name in LATER[LATER.index(drop_from):]:
        shutil.rmtree(ws / name)
    return ws


def _same_mesh(ws_a: Path, ws_b: Path):
    """Equal within float tolerance: the same surface, vertex for vertex up to float noise (the two
    threads of a CPU reduction may add in another order, and decimation then reorders a few vertices)."""
    from pipeline.evaluate import distance_to_points

    va, fa = load_geometry(ws_a / "mesh" / "mesh.ply")
    vb, fb = load_geometry(ws_b / "mesh" / "mesh.ply")
    assert abs(len(fa) - len(fb)) <= 0.01 * len(fb)
    scale = float(np.linalg.norm(vb.max(0) - vb.min(0)))
    d = np.concatenate([distance_to_points(va, vb), distance_to_points(vb, va)])
    # a wrong resume (other weights, another schedule) moves the surface by a voxel, ~1 % of the size
    assert np.mean(d) < 1e-4 * scale and np.percentile(d, 99) < 2e-3 * scale, (np.mean(d) / scale,
                                                                               np.percentile(d, 99) / scale)


def _cfg():
    return load_config("tiny", overrides=POSED_FULL_SETS)


# the mvs and nerf cases retrain the field (~50 s each): `make test-all` runs them; a kill during training
# and its rerun are in test_signal_during_training_then_rerun_gives_the_same_mesh, which `make test` keeps,
# and the depth, fuse and mesh cases test the same resume on the stages after the field
@pytest.mark.parametrize("stage", [pytest.param(s, marks=pytest.mark.slow) for s in ("mvs", "nerf")] + LATER[2:])
def test_crash_in_a_stage_keeps_the_finished_ones_and_the_rerun_matches(stage, posed_full_run, tmp_path, monkeypatch):
    import importlib

    mod = importlib.import_module(f"stages.{stage}")
    ws = _fresh_copy(posed_full_run, tmp_path, stage)
    run = posed_full_run[1]
    real = mod.run

    def crashing(ctx):
        (ctx.out_dir / "partial.bin").write_bytes(b"half an artifact")
        raise RuntimeError(f"simulated crash in {stage}")

    monkeypatch.setattr(mod, "run", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        reconstruct(run, ws, _cfg(), log=lambda s: None)
    assert not (ws / stage).exists() and not list(ws.glob(".tmp-*"))
    report = json.loads((ws / "report.json").read_text())
    assert report["status"] == "failed" and report["failed_stage"] == stage
    finished = ["sfm", "rays"] + LATER[:LATER.index(stage)]
    assert all(read_manifest(ws / s) is not None for s in finished)
    monkeypatch.setattr(mod, "run", real)
    # the rerun of training with a busy process beside it: the same photos and config give the same mesh
    # on a loaded machine (the schedule runs on steps, never on seconds)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if stage == "nerf" else None
    try:
        report = reconstruct(run, ws, _cfg(), log=lambda s: None)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    assert [s for s, e in report["stages"].items() if e["cached"]] == finished
    _same_mesh(ws, posed_full_run[0])


@pytest.mark.parametrize("sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)],
                         ids=["ctrl-c", "sigterm"])
def test_signal_during_training_then_rerun_gives_the_same_mesh(sig, turntable, posed_full_run, tmp_path):
    ws = _fresh_copy(posed_full_run, tmp_path, "nerf")
    cmd = [sys.executable, "-m", "pipeline", "reconstruct", str(turntable), "--preset", "tiny", "--out", str(ws),
           "--poses", str(turntable / "transforms.json"), "--truth", str(turntable / "transforms.json"),
           "--truth-mesh", str(turntable / "ground_truth.ply")] + sum((["--set", s] for s in POSED_FULL_SETS), [])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    err_parts: list[str] = []
    out_parts: list[str] = []
    readers = [threading.Thread(target=lambda s=s, parts=parts: parts.extend(iter(lambda: s.read(256), "")), daemon=True)
               for s, parts in ((proc.stderr, err_parts), (proc.stdout, out_parts))]
    for r in readers:
        r.start()
    # the tiny preset trains in seconds, before its first timed checkpoint: interrupt once the progress
    # bar shows steps; the interrupt itself saves the checkpoint at the next step boundary
    deadline = time.time() + 120
    while time.time() < deadline and "step/s" not in "".join(err_parts) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before training was interrupted"
    proc.send_signal(sig)
    proc.wait(timeout=120)
    for r in readers:
        r.join(timeout=10)
    err, out = "".join(err_parts), "".join(out_parts)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted: finished stages are kept" in err
    assert "checkpoint saved, a rerun resumes from it" in out + err
    assert list(ws.glob(".resume/nerf-*/checkpoint.pt"))
    report = json.loads((ws / "report.json").read_text())
    assert report["status"] == "interrupted" and report["failed_stage"] == "nerf"
    assert not (ws / "nerf").exists() and not list(ws.glob(".tmp-*"))
    assert read_manifest(ws / "sfm") is not None and read_manifest(ws / "rays") is not None
    logs = []
    report = reconstruct(posed_full_run[1], ws, _cfg(), log=logs.append)
    assert report["status"] == "ok"
    assert report["stages"]["sfm"]["cached"] and report["stages"]["rays"]["cached"]
    assert any("resumed from checkpoint at step" in line for line in logs)
    _same_mesh(ws, posed_full_run[0])


@pytest.mark.slow  # 20-45 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_disk_full_while_writing_fails_that_stage_cleanly(posed_full_run, tmp_path, monkeypatch):
    import stages.depth as depth

    ws = _fresh_copy(posed_full_run, tmp_path, "depth")
    real_savez = np.savez_compressed
    calls = {"n": 0}

    def filling_disk(path, **arrays):
        calls["n"] += 1
        if calls["n"] == 3:  # two views written, then the disk is full
            Path(path).write_bytes(b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_savez(path, **arrays)

    monkeypatch.setattr(depth.np, "savez_compressed", filling_disk)
    with pytest.raises(StageError, match=r"\[depth\] the disk is full .*Finished stages are kept \(sfm, rays, mvs, nerf\)"
                                         r".*run the same command again"):
        reconstruct(posed_full_run[1], ws, _cfg(), log=lambda s: None)
    assert not (ws / "depth").exists() and not list(ws.glob(".tmp-*"))
    report = json.loads((ws / "report.json").read_text())
    assert report["status"] == "failed" and "disk is full" in report["error"]
    monkeypatch.setattr(depth.np, "savez_compressed", real_savez)
    report = reconstruct(posed_full_run[1], ws, _cfg(), log=lambda s: None)
    assert report["stages"]["nerf"]["cached"] and not report["stages"]["depth"]["cached"]
    _same_mesh(ws, posed_full_run[0])


def test_disk_full_cli_message_has_no_traceback(turntable, tmp_path):
    """An unwritable --out (here: a file where the folder should be) gives one line and exit code 2."""
    blocker = tmp_path / "out"
    blocker.write_text("not a folder")
    p = subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", str(turntable), "--preset", "tiny",
                        "--out", str(blocker / "ws")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "error:" in p.stderr and "rerun" in p.stderr


@pytest.mark.slow  # retrains the field (~80 s); test_cache.py covers a tampered small artifact in make test
def test_corrupt_checkpoint_or_depth_map_is_detected_and_redone(posed_full_run, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(posed_full_run[0], ws)
    model = ws / "nerf" / "model.pt"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    model.write_bytes(bytes(data))
    npz = sorted((ws / "depth").glob("*.npz"))[0]
    npz.write_bytes(npz.read_bytes()[:-10])  # truncated
    logs = []
    report = reconstruct(posed_full_run[1], ws, _cfg(), log=logs.append)
    assert not report["stages"]["nerf"]["cached"] and not report["stages"]["depth"]["cached"]
    assert any("[nerf] previous artifacts are incomplete or corrupt" in s for s in logs)
    _same_mesh(ws, posed_full_run[0])
