"""The mvs stage on the sample: depths the photos agree on, against the true surface, and the held-out
photos kept away from the training views' depths."""
from __future__ import annotations

import json
import shutil

import numpy as np

from pipeline.config import load_config
from pipeline.evaluate import load_geometry, raycast_depth
from pipeline.runner import reconstruct
from tests.conftest import posed_full_inputs
from vision.depth_maps import ray_distance_to_z
from vision.geometry import pixel_centers, pixels_to_rays


def test_mvs_depths_lie_on_the_true_surface_and_can_keep_the_held_out_photos_away(turntable, turntable_posed_run, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(turntable_posed_run[0], ws)
    report = reconstruct(posed_full_inputs(turntable), ws, load_config("tiny", overrides=["mvs.holdout_photos=false", "mvs.sweep=always"]), until="mvs", log=lambda s: None)
    assert report["status"] == "ok"
    listing = json.loads((ws / "mvs" / "views.json").read_text())
    split = json.loads((ws / "rays" / "split.json").read_text())
    assert split["holdout"], "the sample holds views out"
    train = set(split["train"])
    cams = {c["name"]: c for c in json.loads((ws / "rays" / "cameras.json").read_text())}
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    ref_v, ref_f = load_geometry(turntable / "ground_truth.ply")
    errors_px, valid = [], []
    for row in listing["views"]:
        name = row["name"]
        assert row["split"] == ("train" if name in train else "holdout")
        if name in train:  # a training view is matched against training views only
            assert row["source_views"] and set(row["source_views"]) <= train, row["source_views"]
        with np.load(ws / "mvs" / f"{name}.npz") as f:
            z, conf = f["z_depth"], f["confidence"]
        ok = z > 0
        assert np.all((conf[ok] >= 0.5) & (conf[ok] <= 1.0))
        K = np.asarray(row["K"])
        c2w_world = np.asarray(cams[name]["c2w_world"])
        H, W = z.shape
        t = raycast_depth(ref_v, ref_f, K, c2w_world, H, W).reshape(-1)
        _, d = pixels_to_rays(pixel_centers(H, W), K, c2w_world)
        z_true = ray_distance_to_z(np.where(np.isfinite(t), t, np.nan), d, c2w_world).reshape(H, W) * scene["scale"]
        both = ok & np.isfinite(z_true)
        footprint = z_true[both] / np.sqrt(K[0, 0] * K[1, 1])
        errors_px.append(np.abs(z[both] - z_true[both]) / footprint)
        valid.append(both.mean())
    e = np.concatenate(errors_px)
    # measured on the tiny sample (planes one footprint apart, no sub-plane step): median 0.72 footprints,
    # 90 % within 2.76, 5.8 % beyond 4; 8.2 % of the pixels have a depth (the object is small in the frame)
    assert np.median(e) < 1.0 and np.percentile(e, 90) < 3.5 and np.mean(e > 4) < 0.1, (np.median(e), np.percentile(e, 90))
    assert np.mean(valid) > 0.05, valid


def test_with_masks_the_sweep_is_skipped_and_a_sweep_only_run_says_how_to_get_it(turntable, turntable_posed_run,
                                                                                 tmp_path):
    """mvs.sweep auto on a masked capture: no depth maps (the masked field uses none), but the working size
    and each photo's texture threshold for the depth stage; asking for the sweep's depths then fails
    before any work, naming the key that makes them."""
    import pytest

    from stages.base import StageError

    ws = tmp_path / "ws"
    shutil.copytree(turntable_posed_run[0], ws)
    report = reconstruct(posed_full_inputs(turntable), ws, load_config("tiny"), until="mvs", log=lambda s: None)
    assert report["mvs"]["swept"] is False
    listing = json.loads((ws / "mvs" / "views.json").read_text())
    assert listing["swept"] is False and not list((ws / "mvs").glob("*.npz"))
    assert all(r["texture_min_std"] > 0 for r in listing["views"]) and listing["working_scale"] > 0
    with pytest.raises(StageError, match="mvs.sweep=always"):
        reconstruct(posed_full_inputs(turntable), ws, load_config("tiny", overrides=["nerf.model=none"]),
                    log=lambda s: None)
