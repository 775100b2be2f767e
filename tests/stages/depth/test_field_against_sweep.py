"""On a synthetic capture without masks, whose textured ground is the background, the field's depths
(seeded and supervised by the sweep, refined by the photos) are no worse than the sweep's own."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.evaluate import load_geometry, raycast_depth
from pipeline.runner import RunInputs, reconstruct
from vision.depth_maps import ray_distance_to_z
from vision.geometry import apply_transform, pixel_centers, pixels_to_rays


# ~4 min on 2 cores. Measured 2026-12-24: the field's depths median 0.0026 against the sweep's 0.0043
# normalised units (90th percentile 0.0115 against 0.0185), 81 365 against 75 248 pixels on the object;
# with the fronto-parallel refinement (depth.refine_search=ray) 0.0050, which failed
@pytest.mark.slow
def test_field_depths_are_no_worse_than_the_sweeps_on_a_textured_background(turntable, tmp_path):
    ws = tmp_path / "ws"
    report = reconstruct(RunInputs(image_dir=turntable / "images", poses=turntable / "transforms.json"), ws,
                         load_config("tiny", overrides=["depth.merge_mvs='off'"]), until="depth", log=lambda s: None)
    assert report["status"] == "ok" and report["nerf"]["model"] == "grid"
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    assert not scene["has_masks"]
    v, f = load_geometry(turntable / "ground_truth.ply")
    v = apply_transform(np.asarray(scene["norm_from_world"]), v)
    cams = {c["name"]: c for c in json.loads((ws / "rays" / "cameras.json").read_text())}
    field_err, sweep_err, field_n, sweep_n = [], [], 0, 0
    for row in json.loads((ws / "depth" / "views.json").read_text())["views"]:
        K, H, W = np.asarray(row["K"]), row["height"], row["width"]
        c2w = np.asarray(cams[row["name"]]["c2w"])
        _, dirs = pixels_to_rays(pixel_centers(H, W), K, c2w)
        true = ray_distance_to_z(raycast_depth(v, f, K, c2w, H, W).reshape(-1), dirs, c2w).reshape(H, W)
        on_object = np.isfinite(true)
        with np.load(ws / "depth" / f"{row['name']}.npz") as z:
            z_field = z["z_depth"]
        with np.load(ws / "mvs" / f"{row['name']}.npz") as z:
            z_sweep = z["z_depth"]
        for z, errs in ((z_field, field_err), (z_sweep, sweep_err)):
            ok = on_object & (z > 0)
            errs.append(np.abs(z[ok] - true[ok]))
        field_n += int((on_object & (z_field > 0)).sum())
        sweep_n += int((on_object & (z_sweep > 0)).sum())
    field_med = float(np.median(np.concatenate(field_err)))
    sweep_med = float(np.median(np.concatenate(sweep_err)))
    assert field_med <= sweep_med * 1.05, (field_med, sweep_med)
    assert field_n >= 0.8 * sweep_n, (field_n, sweep_n)  # and it does not get there by keeping fewer depths
