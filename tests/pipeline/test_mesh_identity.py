"""The sample's mesh, byte for byte: a refactor that claims to change no output is held to it.

The checksums in tests/data/sample_mesh_sha256.json are of the whole tiny pipeline's mesh.stl on the
small turntable, one per compute path of the field (the fused C++ kernels and the pure-torch reference
sum in different orders, so their meshes differ in the last bits)."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import POSED_FULL_SETS, ROOT

RECORDED = json.loads((ROOT / "tests" / "data" / "sample_mesh_sha256.json").read_text())["paths"]


def compute_path() -> str:
    """'kernels-avx2', 'kernels' (x86-64 baseline) or 'torch': the field's path in this process."""
    from stages.nerf import kernels

    if kernels.load() is None:
        return "torch"
    return "kernels-avx2" if kernels.isa_flags() else "kernels"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_sample_mesh_is_the_recorded_one(posed_full_run):
    ws, _, report = posed_full_run
    path = compute_path()
    if path not in RECORDED:
        pytest.skip(f"no checksum recorded for the '{path}' compute path on this machine")
    assert report["status"] == "ok"
    assert sha256(ws / "mesh" / "mesh.stl") == RECORDED[path], (
        f"mesh.stl moved on the '{path}' path: if the change meant to move it, record the new checksum in "
        "tests/data/sample_mesh_sha256.json with the reason")


SCRIPT = """
import json, sys
from pathlib import Path
from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
scene, ws, sets = Path(sys.argv[1]), Path(sys.argv[2]), json.loads(sys.argv[3])
run = RunInputs(image_dir=scene / "images", mask_dir=scene / "masks", poses=scene / "transforms.json")
print(json.dumps(reconstruct(run, ws, load_config("tiny", overrides=sets), log=lambda s: None)["status"]))
"""


@pytest.mark.slow
def test_the_pure_torch_path_gives_its_recorded_mesh(turntable, tmp_path):
    env = {**os.environ, "PIPELINE_KERNELS": "torch"}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(turntable), str(tmp_path / "ws"), json.dumps(POSED_FULL_SETS)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-2000:]
    assert sha256(tmp_path / "ws" / "mesh" / "mesh.stl") == RECORDED["torch"]
