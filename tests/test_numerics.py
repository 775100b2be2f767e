"""Numerical stability end to end: the units and the distance from the origin do not change the answer,
and nearly empty volumes do not break fusion or export. (Also: test_render.py for huge / zero densities,
zero-length intervals and rays that miss, in float64 gradcheck; test_fuse.py for ideal depth fused
1e5 m from the origin; test_nerf.py for a learning rate too high; tests/vision/test_alignment.py for triangulation far
from the origin.)"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from vision.cameras import load_transforms_json, write_transforms_json
from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct

# (scale, offset): a 1.2 mm object, the unit scene, a 1.2 km one, and the unit scene 1e5 m from the origin
SCENES = {"1mm": (1e-2, 0.0), "unit": (1.0, 0.0), "1km": (1e4, 0.0), "far": (1.0, 1e5)}


def _rescaled_poses(turntable, tmp_path, scale, offset):
    frames = load_transforms_json(turntable / "transforms.json")
    for f in frames:
        f.c2w = f.c2w.copy()
        f.c2w[:3, 3] = f.c2w[:3, 3] * scale + np.array([offset, -2 * offset, 0.3 * offset])
    path = tmp_path / f"transforms_{scale:g}_{offset:g}.json"
    write_transforms_json(path, frames)
    return path


@pytest.fixture(scope="module")
def rays_at_every_scale(turntable, tmp_path_factory):
    out = {}
    for name, (scale, offset) in SCENES.items():
        tmp = tmp_path_factory.mktemp(f"scale_{name}")
        poses = _rescaled_poses(turntable, tmp, scale, offset)
        ws = tmp / "ws"
        reconstruct(RunInputs(image_dir=turntable / "images", mask_dir=turntable / "masks", poses=poses), ws,
                    load_config("tiny"), until="rays", log=lambda s: None)
        out[name] = ws
    return out


def test_the_normalised_frame_does_not_depend_on_units_or_offset(rays_at_every_scale):
    """The same photos with cameras in mm, m, km or 1e5 m away give the same normalised rays and boxes,
    so everything after `rays` (the NeRF, depth, TSDF) computes the same numbers."""
    # COLMAP triangulates the sparse points for the given poses with a few absolute thresholds, so at
    # 1 mm, 1 km or 1e5 m the robust box moves by up to 0.3 % (measured): the frames agree to 1 %, not to float eps
    ref = rays_at_every_scale["unit"]
    ref_cams = json.loads((ref / "rays" / "cameras.json").read_text())
    ref_scene = json.loads((ref / "rays" / "scene.json").read_text())
    ref_o = np.load(ref / "rays" / "rays_o.npy")
    ref_d = np.load(ref / "rays" / "rays_d.npy")
    for name, ws in rays_at_every_scale.items():
        cams = json.loads((ws / "rays" / "cameras.json").read_text())
        scene = json.loads((ws / "rays" / "scene.json").read_text())
        np.testing.assert_allclose(scene["aabb_norm"], ref_scene["aabb_norm"], atol=1e-2, err_msg=name)
        for a, b in zip(cams, ref_cams):
            ca, cb = np.asarray(a["c2w"]), np.asarray(b["c2w"])
            np.testing.assert_allclose(ca[:3, :3], cb[:3, :3], atol=1e-6, err_msg=name)
            assert np.linalg.norm(ca[:3, 3] - cb[:3, 3]) < 1e-2 * np.linalg.norm(cb[:3, 3]), name
            np.testing.assert_allclose(a["near_far"], b["near_far"], rtol=1e-2, err_msg=name)
        o, d = np.load(ws / "rays" / "rays_o.npy"), np.load(ws / "rays" / "rays_d.npy")
        assert np.isfinite(o).all() and np.isfinite(d).all()
        assert np.abs(o - ref_o).max() < 1e-2 * np.abs(ref_o).max() and np.abs(d - ref_d).max() < 1e-5, name
        # and back: world_from_norm maps the normalised box onto the scaled object
        scale, offset = SCENES[name]
        w = np.asarray(scene["world_from_norm"])
        assert w[0, 0] == pytest.approx(np.asarray(ref_scene["world_from_norm"])[0, 0] * scale, rel=1e-2)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENES))
def test_whole_pipeline_has_the_same_relative_error_at_every_scale(name, turntable, tmp_path):
    scale, offset = SCENES[name]
    poses = _rescaled_poses(turntable, tmp_path, scale, offset)
    import open3d as o3d

    truth = o3d.io.read_triangle_mesh(str(turntable / "ground_truth.ply"))
    v = np.asarray(truth.vertices) * scale + np.array([offset, -2 * offset, 0.3 * offset])
    truth.vertices = o3d.utility.Vector3dVector(v)
    truth_path = tmp_path / "truth.ply"
    o3d.io.write_triangle_mesh(str(truth_path), truth)
    run = RunInputs(image_dir=turntable / "images", mask_dir=turntable / "masks", poses=poses, truth=poses,
                    truth_mesh=truth_path)
    report = reconstruct(run, tmp_path / "ws", load_config("tiny"), log=lambda s: None)
    err = report["mesh"]["error"]
    # measured on the unit scene: 1.3 % of the diagonal; the others must match it, not merely be finite
    assert err["chamfer_rel_diagonal"] < 0.02, err
    assert report["mesh"]["watertight"]


def test_nearly_empty_volume_fuses_and_exports_a_tiny_mesh(tmp_path):
    """One view whose depth covers a 6x6 pixel patch: a scrap of surface, cleaned and exported, or a clear
    'no faces' answer; never a crash, NaN or a file that does not reload."""
    import open3d as o3d

    from stages.fuse.tsdf import fuse_depth_maps
    from stages.mesh.export import export_mesh, mesh_measures

    H, W = 60, 80
    K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])
    z = np.zeros((H, W))
    z[27:33, 37:43] = 1.0
    views = [{"z_depth": z, "K": K, "c2w": np.eye(4), "depth_max": 2.0, "rgb": np.full((H, W, 3), 128, np.uint8)}]
    v, f, c, info = fuse_depth_maps(views, 0.01, 4.0, 0.5)
    assert info["views_used"] == 1
    assert np.isfinite(v).all()
    if len(f):
        m = mesh_measures(v, f)
        assert m["faces"] == len(f) and np.isfinite(m["area"])
        files = export_mesh(tmp_path, v, f, c, "mm")
        back = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
        assert len(back.triangles) == len(f) and files


def test_empty_volume_is_a_clear_stage_error(posed_full_run, tmp_path):
    """Depth maps with no valid pixel reach fusion: the fuse stage says so and where to look."""
    from pipeline.runner import StageError

    ws = tmp_path / "ws"
    shutil.copytree(posed_full_run[0], ws)
    for f in (ws / "depth").glob("*.npz"):
        with np.load(f) as z:
            arrays = dict(z)
        arrays["z_depth"] = np.zeros_like(arrays["z_depth"])
        np.savez_compressed(f, **arrays)
    shutil.rmtree(ws / "fuse")
    from stages import fuse
    from pipeline.runner import StageContext

    out = tmp_path / "fuse_out"
    out.mkdir()
    ctx = StageContext(name="fuse", config=load_config("tiny").fuse, inputs={"rays": ws / "rays", "depth": ws / "depth"},
                       out_dir=out, run=posed_full_run[1], log=lambda s: None)
    with pytest.raises(StageError, match=r"the TSDF holds no surface.*depth/preview"):
        fuse.run(ctx)
