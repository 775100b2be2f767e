"""Known cameras (--poses): features and matches with the given intrinsics, points triangulated for the
fixed poses."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.base import StageContext, StageError

from .features import sift_extraction_options, renumber_images_by_name
from .mapping import run_matching, deterministic_threads


def verify_with_known_poses(db_path: Path, c2w_by_name: dict, max_epipolar_px: float, min_matches: int) -> dict:
    """Replace each image pair's RANSAC-verified matches with the matches that agree with the known
    cameras (Sampson distance under the epipolar geometry the poses imply, in pixels). RANSAC must find
    the geometry among the matches and gives up on a pair of dark, low-texture photos with 70 % wrong
    ones; with the geometry given, each match is simply tested against it."""
    import pycolmap

    from vision.geometry import essential_from_poses, sampson_distance

    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        pair_ids, all_matches = db.read_all_matches()
        kps = {}
        before = after = pairs = 0
        for pid, m in zip(pair_ids, all_matches):
            if len(m) == 0:
                continue
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            im1, im2 = images[i1], images[i2]
            if db.exists_two_view_geometry(i1, i2):
                before += int(len(db.read_two_view_geometry(i1, i2).inlier_matches))
                db.delete_two_view_geometry(i1, i2)
            for i in (i1, i2):
                if i not in kps:
                    kps[i] = np.asarray(db.read_keypoints(i), np.float64)[:, :2]
            c1, c2 = cams[im1.camera_id], cams[im2.camera_id]
            x1 = c1.cam_from_img(kps[i1][m[:, 0]])
            x2 = c2.cam_from_img(kps[i2][m[:, 1]])
            E = essential_from_poses(c2w_by_name[im1.name], c2w_by_name[im2.name])
            focal = 0.5 * (c1.mean_focal_length() + c2.mean_focal_length())
            inliers = m[sampson_distance(x1, x2, E) * focal < max_epipolar_px]
            if len(inliers) < min_matches:
                continue
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.E = E
            geometry.inlier_matches = np.ascontiguousarray(inliers, np.uint32)
            db.write_two_view_geometry(i1, i2, geometry)
            after += int(len(inliers))
            pairs += 1
    finally:
        db.close()
    return {"pairs": pairs, "matches": after, "ransac_matches": before, "max_epipolar_px": max_epipolar_px}


def known_pose_model(ctx: StageContext, kept: list[dict], db_path: Path, image_dir: Path, sparse_dir: Path,
                      feature_dir: Path | None = None, peak_threshold: float | None = None):
    """Features + matches with the given cameras, then points triangulated for the fixed poses."""
    import pycolmap

    from vision.cameras import PosesError, load_poses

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
        pycolmap.extract_features(str(db_path), str(feature_dir or image_dir), image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ropts,
                                  extraction_options=sift_extraction_options(ctx.config, peak_threshold),
                                  device=pycolmap.Device.cpu)
    renumber_images_by_name(db_path)
    matcher, _ = run_matching(db_path, len(assignments), ctx.config)
    pose_by_name = {a[1]: a[2] for a in assignments}
    verified = None
    if ctx.config.known_pose_epipolar_px > 0:
        verified = verify_with_known_poses(db_path, {n: f.c2w for n, f in pose_by_name.items()},
                                           ctx.config.known_pose_epipolar_px, ctx.config.min_num_matches)
        ctx.log(f"[sfm] matches checked against the known cameras: {verified['matches']} in {verified['pairs']} pairs "
                f"within {verified['max_epipolar_px']:g} px of their epipolar lines (RANSAC had kept "
                f"{verified['ransac_matches']})")
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.Reconstruction()
    for cam in db.read_all_cameras():
        rec.add_camera_with_trivial_rig(cam)
    for image in db.read_all_images():
        f = pose_by_name[image.name]
        w2c = np.linalg.inv(f.c2w)
        img = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(w2c[:3, :4]))
    db.close()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = deterministic_threads(ctx.config)
    opts.random_seed = ctx.config.seed
    (sparse_dir / "0").mkdir(parents=True)
    rec = pycolmap.triangulate_points(rec, str(db_path), str(image_dir), str(sparse_dir / "0"), options=opts)
    return rec, matcher, verified
