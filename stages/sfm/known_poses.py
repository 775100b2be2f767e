"""Known cameras (--poses): features and matches with the given intrinsics, points triangulated for the
fixed poses."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.runner import StageContext, StageError

from .features import _extraction_options
from .mapping import _match


def _known_pose_model(ctx: StageContext, kept: list[dict], db_path: Path, image_dir: Path, sparse_dir: Path):
    """Features + matches with the given cameras, then points triangulated for the fixed poses."""
    import pycolmap

    from pipeline.cameras import PosesError, load_poses

    try:
        frames = load_poses(Path(ctx.run.poses), ctx.run.image_dir)
    except PosesError as e:
        raise StageError(str(e)) from None
    by_source = {k["source"]: k for k in kept}
    missing = [f.name for f in frames if Path(f.name).name not in by_source]
    if missing:
        raise StageError(f"poses file {ctx.run.poses} names {len(missing)} photos that are not in "
                         f"{ctx.run.image_dir} (or were skipped): {', '.join(missing[:5])}")
    db = pycolmap.Database.open(str(db_path))
    cam_ids = {}
    assignments = []
    for f in frames:
        k = by_source[Path(f.name).name]
        s = k["scale"]
        fx, fy, cx, cy = f.K[0, 0] * s, f.K[1, 1] * s, f.K[0, 2] * s, f.K[1, 2] * s
        if f.distortion:
            model = "OPENCV"
            params = [fx, fy, cx, cy] + [f.distortion.get(n, 0.0) for n in ("k1", "k2", "p1", "p2")]
        else:
            model, params = "PINHOLE", [fx, fy, cx, cy]
        sig = (model, k["width"], k["height"], tuple(round(p, 9) for p in params))
        if sig not in cam_ids:
            cam = pycolmap.Camera.create_from_model_name(0, model, max(fx, fy), k["width"], k["height"])
            cam.params = params
            cam.has_prior_focal_length = True
            cam_ids[sig] = db.write_camera(cam)
        assignments.append((cam_ids[sig], k["name"], f))
    db.close()
    for cid in sorted(set(a[0] for a in assignments)):
        names = [a[1] for a in assignments if a[0] == cid]
        ropts = pycolmap.ImageReaderOptions()
        ropts.existing_camera_id = cid
        pycolmap.extract_features(str(db_path), str(image_dir), image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ropts,
                                  extraction_options=_extraction_options(ctx.config), device=pycolmap.Device.cpu)
    matcher = _match(db_path, len(assignments), ctx.config)
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.Reconstruction()
    for cam in db.read_all_cameras():
        rec.add_camera_with_trivial_rig(cam)
    pose_by_name = {a[1]: a[2] for a in assignments}
    for image in db.read_all_images():
        f = pose_by_name[image.name]
        w2c = np.linalg.inv(f.c2w)
        img = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(w2c[:3, :4]))
    db.close()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = ctx.config.num_threads
    opts.random_seed = ctx.config.seed
    (sparse_dir / "0").mkdir(parents=True)
    rec = pycolmap.triangulate_points(rec, str(db_path), str(image_dir), str(sparse_dir / "0"), options=opts)
    return rec, matcher
