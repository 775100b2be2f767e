"""Stage `sfm`: photos -> COLMAP sparse model (intrinsics, poses, points) with pycolmap on the CPU.

Artifacts in OUT/sfm/:
  images/          the photos as SfM saw them: EXIF orientation applied, 8-bit RGB, downscaled to
                   ``max_image_side``. Every later stage reads these, never the originals, so there
                   is one orientation convention in the whole pipeline (upright pixels).
  masks/           per-photo masks (255 = object) from alpha channels or the input masks/ folder
  valid/           per-photo valid-pixel masks (255 = a real pixel), from an alpha channel that marks
                   the region an earlier undistortion filled; the rest is padding no stage may learn from
  database.db      COLMAP database (features, matches)
  sparse/0/        COLMAP model (binary): open it in the COLMAP GUI with this images/ folder
  photos.json      per-photo ingest record: original name, size, scale factor, camera group, issues

Convention choice: we apply EXIF orientation ourselves (PIL ``exif_transpose``) and hand COLMAP
upright pixels; COLMAP itself ignores the orientation tag while cv2.imread would apply it.
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
import warnings
from pathlib import Path

import numpy as np

from pipeline.runner import RunInputs, StageContext, StageError

NAME = "sfm"
VERSION = 3
REQUIRES: tuple = ()
SECTION = "sfm"

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}
MAX_PIXELS = 500_000_000  # decode limit: large enough for a 12000x9000 photo, small enough to stop bombs


def list_photos(image_dir: Path) -> list[Path]:
    if not image_dir.exists():
        raise StageError(f"photo folder {image_dir} does not exist; pass a folder of JPEG/PNG photos")
    if not image_dir.is_dir():
        raise StageError(f"{image_dir} is not a folder; pass the folder that holds the photos")
    files = sorted(p for p in image_dir.iterdir() if p.is_file() and not p.name.startswith("."))
    return files


def content_hash(files: list[Path]) -> str:
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode())
        with open(p, "rb") as f:
            for b in iter(lambda: f.read(1 << 20), b""):
                h.update(b)
    return h.hexdigest()


def key_extra(run: RunInputs) -> dict:
    """The photos' (and masks' and poses') content is part of the key: edited photos rerun SfM."""
    files = list_photos(run.image_dir)
    extra = {"photos": content_hash(files)}
    if run.mask_dir and run.mask_dir.is_dir():
        extra["masks"] = content_hash(sorted(p for p in run.mask_dir.iterdir() if p.is_file()))
    if run.poses:
        p = Path(run.poses)
        extra["poses"] = content_hash(sorted(p.rglob("*")) if p.is_dir() else [p]) if p.exists() else str(p)
    return extra


def _exif_info(im) -> dict:
    info = {}
    try:
        exif = im.getexif()
    except Exception:
        return info
    if not exif:
        return info
    info["make"] = str(exif.get(0x010F, "")).strip("\x00 ")
    info["model"] = str(exif.get(0x0110, "")).strip("\x00 ")
    info["orientation"] = int(exif.get(0x0112, 1) or 1)
    try:
        sub = exif.get_ifd(0x8769)
    except Exception:
        sub = {}
    f35 = sub.get(0xA405)
    if f35:
        try:
            info["focal_35mm"] = float(f35)
        except (TypeError, ValueError):
            pass
    return info


def _to_rgb8(im) -> tuple[np.ndarray, np.ndarray | None]:
    """Any PIL image (grey, 16-bit, RGBA, CMYK, palette) -> (H,W,3) uint8 RGB and optional alpha."""
    alpha = None
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        hi = 65535.0 if a.max() > 255 else 255.0
        g = np.clip(a / hi * 255 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(g[..., None], 3, -1), None
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        a = np.asarray(im)
        return np.ascontiguousarray(a[..., :3]), a[..., 3].copy()
    if im.mode != "RGB":
        im = im.convert("RGB")
    return np.asarray(im), alpha


def alpha_is_valid_region(alpha: np.ndarray, border_opaque_min: float = 0.5) -> bool:
    """True when an alpha channel marks the photo's valid pixels, not the object.

    An object mask (NeRF-style RGBA photos) leaves the background transparent, and the background
    is what the image border shows. An alpha that is opaque along most of the border marks instead
    where the image holds data, as undistortion tools write it (transparent only in the corners that
    the undistorted image does not fill); taking it for an object mask would tell the field that the
    whole frame is solid object."""
    a = np.asarray(alpha)
    # a band 3 % in from the edges: undistorted images often carry a transparent frame a pixel or two wide
    r, c = int(0.03 * a.shape[0]), int(0.03 * a.shape[1])
    border = np.concatenate([a[r], a[-1 - r], a[:, c], a[:, -1 - c]])
    return float(np.mean(border > 127)) > border_opaque_min


def ingest_photo(src: Path, max_side: int) -> dict:
    """Decode one photo upright; returns rgb, alpha, scale and metadata. Raises ValueError if unusable."""
    from PIL import Image, ImageOps

    Image.MAX_IMAGE_PIXELS = MAX_PIXELS
    if src.stat().st_size == 0:
        raise ValueError("empty file (0 bytes)")
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            im = Image.open(src)
            orig_size = im.size
            exif = _exif_info(im)
            if im.format == "JPEG" and max(im.size) > 2 * max_side:
                # decode at reduced resolution in the DCT domain: a 12000x9000 photo never
                # needs its full-size buffer
                im.draft(im.mode if im.mode in ("RGB", "L") else "RGB",
                         (im.size[0] * max_side // max(im.size), im.size[1] * max_side // max(im.size)))
            im.load()
        except Exception as e:  # PIL raises many types for broken files
            raise ValueError(f"not a readable image ({type(e).__name__}: {e})") from None
    decoded_size = im.size
    fmt, mode0 = im.format, im.mode
    im = ImageOps.exif_transpose(im)
    rgb, alpha = _to_rgb8(im)
    h, w = rgb.shape[:2]
    scale = 1.0
    if max(h, w) > max_side:
        import cv2

        scale = max_side / max(h, w)
        nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
        rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
        if alpha is not None:
            alpha = cv2.resize(alpha, (nw, nh), interpolation=cv2.INTER_AREA)
        scale = nw / w
    # scale relative to the original upright photo (the JPEG draft may have shrunk it already)
    rotated = exif.get("orientation", 1) in (5, 6, 7, 8)
    orig_upright_w = orig_size[1] if rotated else orig_size[0]
    total_scale = rgb.shape[1] / orig_upright_w
    passthrough = fmt in ("JPEG", "PNG") and mode0 == "RGB" and src.suffix.lower() in (".jpg", ".jpeg", ".png") \
        and exif.get("orientation", 1) == 1 and total_scale == 1.0
    return {"rgb": rgb, "alpha": alpha, "scale": total_scale, "passthrough": passthrough, "orig_size": list(orig_size),
            "decoded_size": list(decoded_size), "exif": exif}


def _stored_name(src: Path) -> str:
    ext = src.suffix.lower()
    return src.name if ext in (".jpg", ".jpeg", ".png") else src.name + ".png"


def ingest(ctx: StageContext) -> tuple[list[dict], list[dict]]:
    """Write upright 8-bit photos and masks into the stage folder; returns (kept, skipped)."""
    import cv2
    from tqdm import tqdm

    cfg = ctx.config
    files = list_photos(ctx.run.image_dir)
    if not files:
        raise StageError(f"photo folder {ctx.run.image_dir} is empty; put the photos (JPEG/PNG) there")
    img_out = ctx.out_dir / "images"
    mask_out = ctx.out_dir / "masks"
    img_out.mkdir()
    kept, skipped, seen, valid_region_alpha = [], [], {}, []
    for src in tqdm(files, desc="[sfm] reading photos", unit="photo", leave=False):
        if src.suffix.lower() not in IMAGE_EXTENSIONS:
            skipped.append({"name": src.name, "reason": f"not an image file type ({src.suffix or 'no extension'})"})
            continue
        digest = hashlib.sha256(src.read_bytes()).hexdigest()
        if digest in seen:
            skipped.append({"name": src.name, "reason": f"duplicate of {seen[digest]}"})
            continue
        try:
            d = ingest_photo(src, cfg.max_image_side)
        except ValueError as e:
            skipped.append({"name": src.name, "reason": str(e)})
            continue
        seen[digest] = src.name
        name = _stored_name(src)
        rgb = d["rgb"]
        if d["passthrough"]:
            # already upright 8-bit RGB at full size: keep the photographer's bytes (no re-encoding loss)
            shutil.copyfile(src, img_out / name)
        else:
            bgr = np.ascontiguousarray(rgb[..., ::-1])
            params = [cv2.IMWRITE_JPEG_QUALITY, 95] if name.lower().endswith((".jpg", ".jpeg")) else []
            ok, buf = cv2.imencode(Path(name).suffix, bgr, params)
            if not ok:
                raise StageError(f"could not encode {src.name} for SfM")
            (img_out / name).write_bytes(buf.tobytes())
        mask = None
        alpha_valid_region = d["alpha"] is not None and alpha_is_valid_region(d["alpha"])
        if alpha_valid_region:
            valid_region_alpha.append(src.name)
            valid_out = ctx.out_dir / "valid"
            valid_out.mkdir(exist_ok=True)
            ok, buf = cv2.imencode(".png", np.where(d["alpha"] >= 250, 255, 0).astype(np.uint8))
            (valid_out / (name + ".png")).write_bytes(buf.tobytes())
        elif d["alpha"] is not None:
            mask = d["alpha"]
        if mask is None and ctx.run.mask_dir is not None:
            cand = [ctx.run.mask_dir / (src.stem + ".png"), ctx.run.mask_dir / (src.name + ".png"),
                    ctx.run.mask_dir / src.name]
            mpath = next((c for c in cand if c.exists()), None)
            if mpath is not None:
                m = cv2.imdecode(np.frombuffer(mpath.read_bytes(), np.uint8), cv2.IMREAD_GRAYSCALE)
                if m is None:
                    raise StageError(f"mask {mpath} is not a readable image; fix or remove it")
                oh, ow = (d["orig_size"][1], d["orig_size"][0])
                if d["exif"].get("orientation", 1) in (5, 6, 7, 8):
                    oh, ow = ow, oh
                if m.shape != (oh, ow) and m.shape != rgb.shape[:2]:
                    raise StageError(f"mask {mpath} is {m.shape[1]}x{m.shape[0]} but photo {src.name} is "
                                     f"{ow}x{oh}; masks must have the photo's size")
                if m.shape != rgb.shape[:2]:
                    m = cv2.resize(m, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA)
                mask = m
        if mask is not None:
            mask_out.mkdir(exist_ok=True)
            ok, buf = cv2.imencode(".png", mask)
            (mask_out / (name + ".png")).write_bytes(buf.tobytes())
        ex = d["exif"]
        kept.append({"name": name, "source": src.name, "width": rgb.shape[1], "height": rgb.shape[0],
                     "scale": d["scale"], "orig_size": d["orig_size"], "exif": ex, "has_mask": mask is not None,
                     "alpha_valid_region": alpha_valid_region,
                     "camera_group": f"{rgb.shape[1]}x{rgb.shape[0]}|{ex.get('make', '')}|{ex.get('model', '')}"})
    for s in skipped:
        ctx.log(f"[sfm] warning: skipped {s['name']}: {s['reason']}")
    if valid_region_alpha:
        ctx.log(f"[sfm] the alpha channel of {len(valid_region_alpha)} photos ({valid_region_alpha[0]}, ...) is opaque "
                "along the image border: taken as the region of valid pixels (the rest is not learnt from), not as an "
                "object mask; pass object masks with a masks/ folder to use them")
    if len(kept) < 3:
        raise StageError(f"only {len(kept)} usable photos in {ctx.run.image_dir} "
                         f"({len(skipped)} skipped); SfM needs at least 3 overlapping photos")
    return kept, skipped


def _camera_groups(kept: list[dict], share: bool) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for k in kept:
        groups.setdefault(k["camera_group"] if share else k["name"], []).append(k)
    return groups


def _prior_params(model: str, first: dict) -> str:
    """COLMAP camera params string from an EXIF 35 mm focal length, '' when there is none."""
    f35 = first["exif"].get("focal_35mm")
    if not f35:
        return ""
    w, h = first["width"], first["height"]
    f = f35 / 36.0 * max(w, h)
    cx, cy = w / 2.0, h / 2.0
    if model == "SIMPLE_RADIAL":
        return f"{f},{cx},{cy},0"
    if model == "SIMPLE_PINHOLE":
        return f"{f},{cx},{cy}"
    if model == "PINHOLE":
        return f"{f},{f},{cx},{cy}"
    if model == "RADIAL":
        return f"{f},{cx},{cy},0,0"
    if model == "OPENCV":
        return f"{f},{f},{cx},{cy},0,0,0,0"
    return ""


def _extraction_options(cfg):
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = cfg.num_threads
    opts.max_image_size = -1  # already downscaled during ingest
    opts.sift.max_num_features = cfg.max_num_features
    return opts


def _match(db_path: Path, n_images: int, cfg) -> str:
    import pycolmap

    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = cfg.num_threads
    if n_images <= cfg.exhaustive_max_images:
        pycolmap.match_exhaustive(str(db_path), matching_options=mopts, device=pycolmap.Device.cpu)
        return "exhaustive"
    popts = pycolmap.SequentialPairingOptions()
    popts.overlap = cfg.sequential_overlap
    pycolmap.match_sequential(str(db_path), matching_options=mopts, pairing_options=popts,
                              device=pycolmap.Device.cpu)
    return "sequential"


def _map(db_path: Path, image_dir: Path, sparse_dir: Path, cfg) -> dict:
    import pycolmap

    if cfg.mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.min_num_matches = cfg.min_num_matches
        if cfg.refine_principal_point not in ("auto", "always", "never"):
            raise StageError(f"sfm.refine_principal_point is '{cfg.refine_principal_point}'; "
                             "use 'auto', 'always' or 'never'")
        opts.ba_refine_principal_point = cfg.refine_principal_point == "always"
        opts.random_seed = cfg.seed
        opts.num_threads = cfg.num_threads
        opts.multiple_models = True
        opts.min_model_size = 3
        return pycolmap.incremental_mapping(str(db_path), str(image_dir), str(sparse_dir), opts)
    if cfg.mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.min_num_matches = cfg.min_num_matches
        opts.random_seed = cfg.seed
        opts.num_threads = cfg.num_threads
        return pycolmap.global_mapping(str(db_path), str(image_dir), str(sparse_dir), opts)
    raise StageError(f"sfm.mapper is '{cfg.mapper}'; use 'incremental' or 'global'")


def _refine_principal_point(rec, cfg, notes: list) -> float:
    """Final bundle adjustment with the principal point free, where the view is wide enough."""
    import pycolmap

    if cfg.refine_principal_point != "auto":
        return 0.0
    fovs = [math.degrees(2 * math.atan(c.width / (2 * c.focal_length_x))) for c in rec.cameras.values()]
    if min(fovs) < cfg.pp_refine_min_fov_deg:
        notes.append(f"principal point kept fixed: field of view {min(fovs):.0f} deg is below "
                     f"{cfg.pp_refine_min_fov_deg:.0f} deg, where it is poorly constrained")
        return 0.0
    t = time.perf_counter()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = True
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = cfg.num_threads
    before = {cid: (float(c.principal_point_x), float(c.principal_point_y)) for cid, c in rec.cameras.items()}
    pycolmap.bundle_adjustment(rec, opts)
    shifts = {cid: math.hypot(c.principal_point_x - before[cid][0], c.principal_point_y - before[cid][1])
              / max(c.width, c.height) for cid, c in rec.cameras.items()}
    worst = max(shifts.values())
    if worst > cfg.pp_max_shift:
        # real lenses sit within ~1-2 % of the centre; a larger move is the principal point trading off
        # against the poses (measured: two 8-photo cameras, 0.13 -> 1.4 deg): put it back, re-adjust
        for cid, c in rec.cameras.items():
            c.principal_point_x, c.principal_point_y = before[cid]
        opts.refine_principal_point = False
        pycolmap.bundle_adjustment(rec, opts)
        notes.append(f"principal point kept fixed: refining it moved it by {100 * worst:.1f} % of the image "
                     f"(more than {100 * cfg.pp_max_shift:.0f} %), a sign it was trading off against the poses")
    else:
        notes.append(f"principal point refined in a final bundle adjustment (field of view {min(fovs):.0f} deg, "
                     f"moved by up to {100 * worst:.2f} % of the image)")
    return time.perf_counter() - t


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


def scene_geometry(centres: np.ndarray, points: np.ndarray) -> dict:
    """How well the cameras and points constrain depth: the span of the camera centres over the median
    camera-to-point distance (0 for pure rotation), and the sparse points' thinnest principal spread
    over their widest (0 when all lie on one plane). Robust to a few stray points (5-95 % trim)."""
    out = {"baseline_ratio": None, "planar_ratio": None}
    centres, points = np.asarray(centres, np.float64), np.asarray(points, np.float64)
    if len(centres) >= 2 and len(points) >= 10:
        span = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
        sub = points[:: max(1, len(points) // 2000)]
        dist = float(np.median(np.linalg.norm(sub[None] - centres[:, None], axis=-1)))
        out["baseline_ratio"] = span / dist if dist > 0 else None
    if len(points) >= 10:
        lo, hi = np.percentile(points, [5, 95], axis=0)
        core = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if len(core) >= 10:
            sv = np.linalg.svd(core - core.mean(0), compute_uv=False)
            out["planar_ratio"] = float(sv[2] / sv[0]) if sv[0] > 0 else None
    return out


def run(ctx: StageContext) -> dict:
    import pycolmap

    cfg = ctx.config
    pycolmap.set_random_seed(cfg.seed)
    pycolmap.logging.minloglevel = 1  # COLMAP's per-image INFO lines drown the progress bars
    timings = {}
    t = time.perf_counter()
    kept, skipped = ingest(ctx)
    timings["ingest"] = time.perf_counter() - t
    image_dir = ctx.out_dir / "images"
    db_path = ctx.out_dir / "database.db"
    sparse_dir = ctx.out_dir / "sparse"
    sparse_dir.mkdir()
    notes = []
    n_valid_region = sum(k["alpha_valid_region"] for k in kept)
    if n_valid_region:
        notes.append(f"the alpha channel of {n_valid_region} photos is opaque along the image border: taken as the "
                     "region of valid pixels (as undistortion writes it), not as an object mask")
    if ctx.run.poses:
        t = time.perf_counter()
        rec, matcher = _known_pose_model(ctx, kept, db_path, image_dir, sparse_dir)
        timings["features_matching_triangulation"] = time.perf_counter() - t
        models_found = 1
        pose_source = "given"
    else:
        t = time.perf_counter()
        groups = _camera_groups(kept, cfg.share_intrinsics)
        for gname, members in groups.items():
            ropts = pycolmap.ImageReaderOptions()
            ropts.camera_model = cfg.camera_model
            ropts.camera_params = _prior_params(cfg.camera_model, members[0])
            pycolmap.extract_features(str(db_path), str(image_dir), image_names=[m["name"] for m in members],
                                      camera_mode=pycolmap.CameraMode.SINGLE if cfg.share_intrinsics
                                      else pycolmap.CameraMode.PER_IMAGE,
                                      reader_options=ropts, extraction_options=_extraction_options(cfg),
                                      device=pycolmap.Device.cpu)
        timings["features"] = time.perf_counter() - t
        db = pycolmap.Database.open(str(db_path))
        n_kp = {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
        db.close()
        t = time.perf_counter()
        matcher = _match(db_path, len(kept), cfg)
        db = pycolmap.Database.open(str(db_path))
        n_pairs = db.num_verified_image_pairs()
        db.close()
        timings["matching"] = time.perf_counter() - t
        median_kp = float(np.median(list(n_kp.values()))) if n_kp else 0.0
        few = (f" The photos have few features (median {median_kp:.0f} per photo): the surfaces look "
               "textureless." if median_kp < 500 else "")
        if n_pairs == 0:
            raise StageError(
                f"SfM found no image pairs with enough matching features among {len(kept)} photos "
                f"(median {median_kp:.0f} SIFT features per photo). The surfaces look textureless or the "
                "photos do not overlap. Try: more overlap between neighbouring photos (60-80 %), a "
                "textured background or markers beside the object, matte spray on shiny parts, or give "
                "known camera poses with --poses.")
        t = time.perf_counter()
        models = _map(db_path, image_dir, sparse_dir, cfg)
        timings["mapping"] = time.perf_counter() - t
        models_found = len(models)
        if not models:
            raise StageError(
                f"SfM could not build a model from {len(kept)} photos ({n_pairs} matched pairs, median "
                f"{median_kp:.0f} features per photo).{few} Try: more overlap and baseline between photos, a "
                "textured background, or known poses with --poses.")
        best_id = max(models, key=lambda i: models[i].num_reg_images())
        rec = models[best_id]
        timings["principal_point_ba"] = _refine_principal_point(rec, cfg, notes)
        if models_found > 1:
            sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
            notes.append(f"{models_found} separate models found (sizes {sizes}); kept the largest. "
                         "The photos may show unrelated scenes or have a gap in overlap.")
            ctx.log(f"[sfm] warning: {notes[-1]}")
        # keep exactly one model, as sparse/0
        shutil.rmtree(sparse_dir)
        (sparse_dir / "0").mkdir(parents=True)
        rec.write(str(sparse_dir / "0"))
        pose_source = "sfm"
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    unregistered = [k["source"] for k in kept if k["name"] not in registered]
    n_reg = len(registered)
    pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    centres = np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()])
    geometry = scene_geometry(centres, pts)
    if pose_source == "sfm" and n_reg >= 2 and len(pts) < max(50, 5 * n_reg):
        # COLMAP's answer to a camera turning in place: a few images "registered" around almost no points
        raise StageError(
            f"SfM registered {n_reg} of {len(kept)} photos but triangulated only {len(pts)} points: the photos "
            "have too little baseline (the camera rotated in place or barely moved) or too little overlap, so "
            "depth cannot be recovered. Take the photos while walking around the object, moving the camera by "
            "at least a tenth of its distance between neighbouring shots, or give known poses with --poses.")
    if geometry["baseline_ratio"] is not None and geometry["baseline_ratio"] < cfg.min_baseline_ratio:
        raise StageError(
            f"the camera centres span only {100 * geometry['baseline_ratio']:.2f} % of the distance to the scene "
            f"({n_reg} registered photos): the camera rotated in place (or barely moved), so depth cannot be "
            "triangulated and any mesh would be wrong. Take the photos while walking around the object, "
            "moving the camera by at least a tenth of its distance between neighbouring shots.")
    if geometry["planar_ratio"] is not None and geometry["planar_ratio"] < cfg.planar_thickness_ratio:
        notes.append(f"degenerate geometry: the sparse points lie on one plane (thickness "
                     f"{100 * geometry['planar_ratio']:.2f} % of their extent); the focal length and the "
                     "scene's depth are weakly constrained: check the result, or give known poses with --poses.")
        ctx.log(f"[sfm] warning: {notes[-1]}")
    if n_reg < max(3, math.ceil(cfg.min_registered_fraction * len(kept))):
        raise StageError(
            f"SfM registered only {n_reg} of {len(kept)} photos (unregistered: "
            f"{', '.join(unregistered[:10])}{'...' if len(unregistered) > 10 else ''}). Try: more overlap "
            "between photos, fewer blurred photos, or known poses with --poses.")
    if unregistered:
        ctx.log(f"[sfm] warning: {len(unregistered)} photos not registered: {', '.join(unregistered)}")
    (ctx.out_dir / "photos.json").write_text(json.dumps({"kept": kept, "skipped": skipped}, indent=2, default=str))
    cams = {cid: c for cid, c in rec.cameras.items()}
    return {
        "images_total": len(kept) + len(skipped),
        "images_usable": len(kept),
        "images_registered": n_reg,
        "unregistered": unregistered,
        "skipped": skipped,
        "reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "points": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "cameras": [{"model": c.model_name, "width": c.width, "height": c.height,
                     "params": [float(p) for p in c.params]} for c in cams.values()],
        "models_found": models_found,
        "matcher": matcher,
        "mapper": cfg.mapper if pose_source == "sfm" else "triangulation of given poses",
        "pose_source": pose_source,
        "points_bounds": [pts.min(0).tolist(), pts.max(0).tolist()] if len(pts) else None,
        "baseline_ratio": geometry["baseline_ratio"], "planar_ratio": geometry["planar_ratio"],
        "notes": notes,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
