"""Reading the photo folder: decode upright, 8-bit RGB, masks and valid-pixel alphas, skip what is unusable.

Formats: what Pillow reads (JPEG, PNG, TIFF, BMP, WebP, AVIF), HEIC/HEIF through pillow-heif (the
primary image of a burst, 10-bit brought to 8), camera RAW through rawpy (LibRaw: demosaiced with the
camera's white balance at one exposure for the whole capture, so that the photometric stages see no
flicker; a RAW and a JPEG of the same shot count once, as the RAW)."""
from __future__ import annotations

import hashlib
import shutil
import warnings
from pathlib import Path

import numpy as np

from stages.base import RunInputs, StageContext, StageError

HEIF_EXTENSIONS = {".heic", ".heif", ".hif"}
RAW_EXTENSIONS = {".dng", ".cr2", ".cr3", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf", ".orf", ".rw2", ".pef",
                  ".srw", ".rwl", ".3fr", ".iiq"}
IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".avif"} | HEIF_EXTENSIONS | RAW_EXTENSIONS
RAW_WHITE = 0.9
"""The capture's RAW exposure puts the median photo's 99th-percentile brightness (linear) here."""
MAX_PIXELS = 500_000_000  # decode limit: large enough for a 12000x9000 photo, small enough to stop bombs


def list_photos(image_dir: Path) -> list[Path]:
    """The photo folder's files in name order; a video file alone is a list of one."""
    from .video import VIDEO_EXTENSIONS

    if not image_dir.exists():
        raise StageError(f"photo folder {image_dir} does not exist; pass a folder of JPEG/PNG photos or a video")
    if image_dir.is_file() and image_dir.suffix.lower() in VIDEO_EXTENSIONS:
        return [image_dir]
    if not image_dir.is_dir():
        raise StageError(f"{image_dir} is not a folder or a video; pass the folder that holds the photos, or a "
                         f"video ({' '.join(sorted(VIDEO_EXTENSIONS))})")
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


def _register_heif() -> None:
    import pillow_heif

    pillow_heif.register_heif_opener()  # idempotent; upright on read (the HEIF's own rotation applied)


def _raw_exif(src: Path, raw) -> dict:
    """Make, model and the focal length of a RAW: LibRaw's, and the 35 mm equivalent from the TIFF tags of a
    TIFF-based RAW (DNG, NEF, CR2, ARW, ...), which LibRaw does not hand on."""
    info = {"orientation": 1}  # LibRaw turns the photo upright
    try:
        if raw.other.focal_length > 0:
            info["focal_mm"] = float(raw.other.focal_length)
    except Exception:  # noqa: BLE001 - a field LibRaw does not fill
        pass
    try:
        import tifffile

        with tifffile.TiffFile(src) as t:
            tags = {tg.code: tg.value for page in t.pages[:1] for tg in page.tags.values()}
            exif = t.pages[0].tags.get(34665)
            if exif is not None and isinstance(exif.value, dict):  # tifffile names the EXIF IFD's tags
                tags.update(exif.value)
        for code, key in ((271, "make"), (272, "model")):
            if isinstance(tags.get(code), str):
                info[key] = tags[code].strip("\x00 ")
        f35 = tags.get(41989, tags.get("FocalLengthIn35mmFilm"))
        if f35:
            info["focal_35mm"] = float(f35)
    except Exception:  # noqa: BLE001 - not a TIFF container (CR3, RAF): LibRaw's figures only
        pass
    return info


def raw_linear_white(path: Path) -> float:
    """The 99th percentile of a RAW's linear brightness (camera white balance, no auto-brightening), in
    [0, 1], from a half-size demosaic."""
    import rawpy

    with rawpy.imread(str(path)) as raw:
        lin = raw.postprocess(half_size=True, use_camera_wb=True, no_auto_bright=True, adjust_maximum_thr=0.0,
                              gamma=(1, 1), output_bps=16)
    return float(np.percentile(lin.mean(-1), 99)) / 65535.0


def capture_raw_brightness(paths: list[Path], max_probe: int = 12) -> float:
    """One brightening factor for every RAW of a capture: the median photo's 99th percentile to RAW_WHITE
    (up to ``max_probe`` photos, evenly spaced). Photo-by-photo auto-brightening would make the same
    surface change brightness between views."""
    if not paths:
        return 1.0
    step = max(1, len(paths) // max_probe)
    whites = []
    for p in paths[::step][:max_probe]:
        try:
            whites.append(raw_linear_white(p))
        except Exception:  # noqa: BLE001 - an unreadable RAW is named when it is read
            continue
    white = float(np.median(whites)) if whites else 0.0
    return float(np.clip(RAW_WHITE / white, 1.0 / 16, 64.0)) if white > 0 else 1.0


def decode_raw(src: Path, brightness: float) -> tuple[np.ndarray, dict]:
    """A RAW demosaiced to upright 8-bit sRGB at the capture's ``brightness``, and its metadata."""
    import rawpy

    try:
        with rawpy.imread(str(src)) as raw:
            info = _raw_exif(src, raw)
            # adjust_maximum_thr 0: LibRaw would otherwise lower a photo's white point to its own brightest
            # pixel, a per-photo brightening
            # gamma (2.4, 12.92): the sRGB curve (LibRaw's default is BT.709's)
            rgb = raw.postprocess(use_camera_wb=True, no_auto_bright=True, adjust_maximum_thr=0.0,
                                  bright=float(brightness), gamma=(2.4, 12.92), output_bps=8)
    except Exception as e:  # LibRaw raises its own types for what it does not know
        raise ValueError(f"not a RAW LibRaw can read ({type(e).__name__}: {e})") from None
    return np.ascontiguousarray(rgb), info


def ingest_photo(src: Path, max_side: int, raw_brightness: float = 1.0) -> dict:
    """Decode one photo upright; returns rgb, alpha, scale and metadata. Raises ValueError if unusable."""
    from PIL import Image, ImageOps

    Image.MAX_IMAGE_PIXELS = MAX_PIXELS
    if src.stat().st_size == 0:
        raise ValueError("empty file (0 bytes)")
    if src.suffix.lower() in RAW_EXTENSIONS:
        return _ingest_raw(src, max_side, raw_brightness)
    if src.suffix.lower() in HEIF_EXTENSIONS:
        _register_heif()
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            im = Image.open(src)
            orig_size = im.size
            exif = _exif_info(im)
            frames = int(getattr(im, "n_frames", 1) or 1)
            if frames > 1 and im.format == "HEIF":
                exif["images_in_file"] = frames  # a burst: the primary image is the one read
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


def _ingest_raw(src: Path, max_side: int, brightness: float) -> dict:
    rgb, exif = decode_raw(src, brightness)
    h, w = rgb.shape[:2]
    scale = 1.0
    if max(h, w) > max_side:
        import cv2

        scale = max_side / max(h, w)
        rgb = cv2.resize(rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        scale = rgb.shape[1] / w
    return {"rgb": rgb, "alpha": None, "scale": scale, "passthrough": False, "orig_size": [w, h],
            "decoded_size": [w, h], "exif": exif}


def _frames_of_videos(ctx: StageContext, files: list[Path]):
    """The list with each video replaced by its chosen frames (stages/sfm/video.py; figures in
    OUT/sfm/video.json). Returns (files, {frame: video name}, skipped videos). A video that cannot be
    read, or barely moves, is skipped with its reason when there is anything else to read; alone, the
    clip that barely moves stops the stage with that reason."""
    import json

    from .video import VIDEO_EXTENSIONS, extract

    videos = [p for p in files if p.suffix.lower() in VIDEO_EXTENSIONS]
    if not videos:
        return files, {}, []
    cfg = ctx.config
    out, from_video, skipped, figures = [p for p in files if p not in videos], {}, [], []
    for v in videos:
        try:
            frames, info = extract(v, ctx.out_dir / "frames", cfg.video_frames, cfg.video_max_frames, ctx.log)
        except ValueError as e:
            skipped.append({"name": v.name, "reason": str(e)})
            continue
        except StageError as e:
            if len(videos) == 1 and not out:
                raise
            skipped.append({"name": v.name, "reason": str(e)})
            continue
        figures.append(info)
        out += frames
        from_video.update({f: v.name for f in frames})
    (ctx.out_dir / "video.json").write_text(json.dumps({"videos": figures}))
    return out, from_video, skipped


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
    listed = files
    files, from_video, video_skipped = _frames_of_videos(ctx, files)
    img_out = ctx.out_dir / "images"
    mask_out = ctx.out_dir / "masks"
    img_out.mkdir()
    kept, skipped, seen, valid_region_alpha = [], list(video_skipped), {}, []
    raws = [p for p in files if p.suffix.lower() in RAW_EXTENSIONS]
    raw_by_stem = {p.stem: p for p in raws}
    raw_brightness = capture_raw_brightness(raws) if raws else 1.0
    if raws:
        ctx.log(f"[sfm] {len(raws)} RAW photo(s): demosaiced with the camera's white balance, one exposure for "
                f"the whole capture (x{raw_brightness:.3g} linear)")
    for src in tqdm(files, desc="[sfm] reading photos", unit="photo", leave=False):
        if src.suffix.lower() not in IMAGE_EXTENSIONS:
            skipped.append({"name": src.name, "reason": f"not an image file type ({src.suffix or 'no extension'})"})
            continue
        if src.suffix.lower() not in RAW_EXTENSIONS and src.stem in raw_by_stem:
            skipped.append({"name": src.name, "reason": f"the RAW {raw_by_stem[src.stem].name} of the same shot is used"})
            continue
        digest = hashlib.sha256(src.read_bytes()).hexdigest()
        if digest in seen:
            skipped.append({"name": src.name, "reason": f"duplicate of {seen[digest]}"})
            continue
        try:
            d = ingest_photo(src, cfg.max_image_side, raw_brightness)
        except ValueError as e:
            skipped.append({"name": src.name, "reason": str(e)})
            continue
        seen[digest] = src.name
        if d["exif"].get("images_in_file", 1) > 1:
            ctx.log(f"[sfm] {src.name} holds {d['exif']['images_in_file']} images (a burst): its primary image is used")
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
        kept.append({"name": name, "source": src.name, "video": from_video.get(src), "width": rgb.shape[1],
                     "height": rgb.shape[0],
                     "scale": d["scale"], "orig_size": d["orig_size"], "exif": ex, "has_mask": mask is not None,
                     "alpha_valid_region": alpha_valid_region,
                     "camera_group": f"{rgb.shape[1]}x{rgb.shape[0]}|{ex.get('make', '')}|{ex.get('model', '')}"})
    shutil.rmtree(ctx.out_dir / "frames", ignore_errors=True)  # copied into images/
    for s in skipped:
        ctx.log(f"[sfm] warning: skipped {s['name']}: {s['reason']}")
    if valid_region_alpha:
        ctx.log(f"[sfm] the alpha channel of {len(valid_region_alpha)} photos ({valid_region_alpha[0]}, ...) is opaque "
                "along the image border: taken as the region of valid pixels (the rest is not learnt from), not as an "
                "object mask; pass object masks with a masks/ folder to use them")
    if len(kept) < 3:
        from .video import VIDEO_EXTENSIONS

        found = {}
        for p in listed:
            found[p.suffix.lower() or "(none)"] = found.get(p.suffix.lower() or "(none)", 0) + 1
        raise StageError(f"only {len(kept)} usable photos in {ctx.run.image_dir} ({len(skipped)} skipped); SfM needs "
                         "at least 3 overlapping photos. Found: " + ", ".join(f"{n} {e}" for e, n in sorted(found.items()))
                         + ". Read: photos " + " ".join(sorted(IMAGE_EXTENSIONS)) + ", videos "
                         + " ".join(sorted(VIDEO_EXTENSIONS)))
    return kept, skipped
