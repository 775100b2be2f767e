"""Untrusted files: nothing read from a photo folder, a poses file, a config or a workspace can run code
or reach outside the folder it belongs to."""
from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import torch

from vision.cameras import PosesError, load_transforms_json
from pipeline.config import ConfigError, load_config


class _Payload:
    """Unpickling this runs code (it creates a file): what a hostile checkpoint would do."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def _hostile_torch_file(path, marker):
    torch.save({"step": 3, "model": _Payload(str(marker))}, path)


def test_checkpoints_and_models_are_never_unpickled(tmp_path, posed_full_run):
    from stages.nerf.model import load_model
    from stages.nerf.trainer import load_checkpoint

    marker = tmp_path / "pwned"
    ckpt = tmp_path / "checkpoint.pt"
    _hostile_torch_file(ckpt, marker)
    # a resume checkpoint that is not plain tensors is ignored (training starts over), never executed
    assert load_checkpoint(ckpt, "cpu") is None
    assert not marker.exists()
    nerf_dir = tmp_path / "nerf"
    nerf_dir.mkdir()
    (nerf_dir / "model.json").write_text((posed_full_run[0] / "nerf" / "model.json").read_text())
    _hostile_torch_file(nerf_dir / "model.pt", marker)
    with pytest.raises(pickle.UnpicklingError):
        load_model(nerf_dir)
    assert not marker.exists()


@pytest.mark.parametrize("file_path", ["../secret.png", "/etc/hostname", "images/../../secret.png", "link.png"])
def test_frame_paths_cannot_escape_the_photo_folder(tmp_path, file_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (tmp_path / "secret.png").write_bytes(b"x")
    (photos / "link.png").symlink_to(tmp_path / "secret.png")  # a link that leads out of the folder
    (tmp_path / "t.json").write_text(json.dumps({"fl_x": 100, "w": 10, "h": 10, "frames": [
        {"file_path": file_path, "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(PosesError, match="outside the photo folder"):
        load_transforms_json(tmp_path / "t.json", photo_dir=photos)


def test_yaml_config_cannot_construct_objects(tmp_path):
    marker = tmp_path / "pwned"
    cfg = tmp_path / "evil.yaml"
    cfg.write_text(f"nerf:\n  seed: !!python/object/apply:os.makedirs ['{marker}']\n")
    with pytest.raises(ConfigError, match=r"evil.yaml: not a plain YAML config"):
        load_config("tiny", files=[cfg])
    assert not marker.exists()


def test_depth_maps_with_objects_are_refused(tmp_path):
    """Artifacts are read with numpy's allow_pickle=False: an object array inside an .npz is an error."""
    f = tmp_path / "view.npz"
    np.savez(f, z_depth=np.array([_Payload(str(tmp_path / "pwned"))], dtype=object))
    with np.load(f) as z, pytest.raises(ValueError, match="allow_pickle"):
        z["z_depth"]
    assert not (tmp_path / "pwned").exists()
