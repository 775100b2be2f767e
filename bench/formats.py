"""The photos people have (issue 39): HEIC, camera RAW and video against the JPEG/PNG runs they stand for.

    python -m bench.formats [heic] [dng] [video-speed] [video-sample]   # all by default; bench/formats.json

- heic: kermit's 11 JPEGs converted to HEIC (pillow-heif, quality 90, EXIF kept); the sfm stage on both,
  the registered photos and the rotation between the two runs' cameras (after aligning their centres);
  beside it the same for the JPEGs saved again at quality 90 (the loss without the format).
- dng: the built-in sample's photos written as Bayer-mosaiced DNGs (RGGB, linear 12-bit); the whole
  pipeline (balanced) on both, F-score and Chamfer against the sample's truth mesh.
- video-sample: the sample filmed on a shaky ring with motion-blurred stretches, against its photos
  (both with the renderer's masks): registered frames, blurred frames kept, F-score.
- video-speed: a synthetic 1080p H.264 clip (a pan across a textured image) of 20 s and of 60 s at 30 fps;
  the frame choice's seconds and peak memory (the process's RSS growth) for each.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.registry import BENCH

OUT = BENCH / "formats.json"
KERMIT = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "bundler_kermit" / "images"


def _c2w_by_stem(sfm_dir: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(sfm_dir / "sparse" / "0"))
    out = {}
    for im in rec.images.values():
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        out[im.name.split(".")[0]] = np.linalg.inv(w2c)
    return out


def heic(tmp: Path) -> dict:
    import pillow_heif
    from PIL import Image

    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from vision.geometry import rotation_angle_deg, umeyama_sim3

    pillow_heif.register_heif_opener()
    heic_dir, jpeg90_dir = tmp / "heic", tmp / "jpeg90"
    heic_dir.mkdir()
    jpeg90_dir.mkdir()
    for p in sorted(KERMIT.glob("*.jpg")):
        im = Image.open(p)
        im.save(heic_dir / (p.stem + ".heic"), quality=90, exif=im.info.get("exif", b""))
        # the same loss without the format: the JPEGs saved again at quality 90
        im.save(jpeg90_dir / (p.stem + ".jpg"), quality=90, exif=im.info.get("exif", b""))
    runs = {}
    for kind, folder in (("jpeg", KERMIT), ("heic", heic_dir), ("jpeg90", jpeg90_dir)):
        t = time.perf_counter()
        rep = reconstruct(RunInputs(image_dir=folder), tmp / kind, load_config("balanced"), until="sfm", log=lambda s: None)
        runs[kind] = {"registered": rep["sfm"]["images_registered"], "seconds": round(time.perf_counter() - t, 1),
                      "c2w": _c2w_by_stem(tmp / kind / "sfm")}
    def rotation_to_jpeg(kind):
        common = sorted(set(runs["jpeg"]["c2w"]) & set(runs[kind]["c2w"]))
        a = np.stack([runs[kind]["c2w"][n] for n in common])
        b = np.stack([runs["jpeg"]["c2w"][n] for n in common])
        _, R, _ = umeyama_sim3(a[:, :3, 3], b[:, :3, 3])
        rot = [float(rotation_angle_deg(R @ x[:3, :3] @ y[:3, :3].T)) for x, y in zip(a, b)]
        return len(common), round(float(np.median(rot)), 4), round(float(np.max(rot)), 4)

    same, med, mx = rotation_to_jpeg("heic")
    _, med90, mx90 = rotation_to_jpeg("jpeg90")
    return {"photos": len(list(KERMIT.glob("*.jpg"))), "registered_jpeg": runs["jpeg"]["registered"],
            "registered_heic": runs["heic"]["registered"], "same_photos": same,
            "rotation_deg_median": med, "rotation_deg_max": mx,
            "jpeg_q90_rotation_deg_median": med90, "jpeg_q90_rotation_deg_max": mx90,
            "sfm_seconds": {k: runs[k]["seconds"] for k in runs}}


def dng(tmp: Path) -> dict:
    from PIL import Image

    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from pipeline.__main__ import SAMPLE_SCENE
    from scenes.synth import SynthOptions, render_scene

    from scenes.dng import write_dng

    photos = render_scene(SAMPLE_SCENE, tmp / "sample", SynthOptions(), progress=False)
    dng_dir = tmp / "dng" / "images"
    dng_dir.mkdir(parents=True)
    for p in sorted((photos / "images").iterdir()):
        write_dng(dng_dir / (p.stem + ".dng"), np.asarray(Image.open(p).convert("RGB")))
    # the truth's cameras under the names the DNGs are stored by (0000.dng -> 0000.dng.png)
    truth = json.loads((photos / "transforms.json").read_text())
    for fr in truth["frames"]:
        fr["file_path"] = str(Path(fr["file_path"]).with_suffix(".dng.png"))
    (tmp / "dng" / "transforms.json").write_text(json.dumps(truth))
    sets = [f"mesh.marker_size_mm={SynthOptions().marker_size_m * 1000:g}"]
    out = {}
    for kind, folder in (("png", photos / "images"), ("dng", dng_dir)):
        t = time.perf_counter()
        rep = reconstruct(RunInputs(image_dir=folder, mask_dir=photos / "masks", truth_mesh=photos / "ground_truth.ply",
                                    truth=photos / "transforms.json" if kind == "png" else tmp / "dng" / "transforms.json"),
                          tmp / f"ws_{kind}", load_config("balanced", overrides=sets), log=lambda s: None)
        err = rep.get("mesh", {}).get("error", {})
        out[kind] = {"registered": rep["sfm"]["images_registered"], "views": rep["sfm"]["images_total"],
                     "fscore": err.get("fscore"), "chamfer_pct": (100 * err["chamfer_rel_diagonal"]
                                                                   if err.get("chamfer_rel_diagonal") else None),
                     "seconds": round(time.perf_counter() - t, 1), "error": err.get("error")}
    return out


def video_sample(tmp: Path) -> dict:
    """The sample filmed: 240 views on one shaky ring (the renderer's jitter: +-3 deg, +-5 % radius) at
    30 fps, three stretches of 20 frames motion-blurred (each the mean of 5 neighbouring views); the
    whole pipeline on the clip and on the sample's 24 photos, both with the renderer's masks (the truth is
    the object alone), the same settings."""
    import av
    from PIL import Image

    from pipeline.__main__ import SAMPLE_SCENE
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from scenes.synth import SynthOptions, render_scene

    ring = render_scene(SAMPLE_SCENE, tmp / "ring", SynthOptions(views=240, elevations_deg=(32.0,)), progress=False)
    photos = render_scene(SAMPLE_SCENE, tmp / "photos", SynthOptions(), progress=False)
    views = [np.asarray(Image.open(p).convert("RGB"), np.float64) for p in sorted((ring / "images").iterdir())]
    blurred = set()
    for start in (40, 110, 180):
        blurred |= set(range(start, start + 20))
    clip = tmp / "clip.mp4"
    with av.open(str(clip), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = views[0].shape[1], views[0].shape[0], "yuv420p"
        s.options = {"crf": "18"}
        for i in range(len(views)):
            img = np.mean(views[max(0, i - 2):i + 3], 0) if i in blurred else views[i]
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.clip(img, 0, 255).astype(np.uint8), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    # the true cameras and the renderer's masks under the frames' names (frame i is view i): the sample's
    # truth is the object alone, so both runs take its masks (without, the floor counts as error)
    truth = json.loads((ring / "transforms.json").read_text())
    clip_masks = tmp / "clip_masks"
    clip_masks.mkdir()
    for i, (fr, m) in enumerate(zip(truth["frames"], sorted((ring / "masks").iterdir()))):
        fr["file_path"] = f"clip_{i:06d}.jpg"
        (clip_masks / f"clip_{i:06d}.png").write_bytes(m.read_bytes())
    (tmp / "clip_truth.json").write_text(json.dumps(truth))
    sets = [f"mesh.marker_size_mm={SynthOptions().marker_size_m * 1000:g}"]
    out = {"clip_frames": len(views), "clip_seconds": round(len(views) / 30.0, 1), "blurred_frames": len(blurred)}
    for kind, image_dir, mask_dir, truth_path in (
            ("photos", photos / "images", photos / "masks", photos / "transforms.json"),
            ("video", clip, clip_masks, tmp / "clip_truth.json")):
        t = time.perf_counter()
        rep = reconstruct(RunInputs(image_dir=image_dir, mask_dir=mask_dir, truth=truth_path,
                                    truth_mesh=photos / "ground_truth.ply"),
                          tmp / f"ws_{kind}", load_config("balanced", overrides=sets), log=lambda s: None)
        err = rep.get("mesh", {}).get("error", {})
        out[kind] = {"registered": rep["sfm"]["images_registered"], "views": rep["sfm"]["images_total"],
                     "fscore": err.get("fscore"), "seconds": round(time.perf_counter() - t, 1),
                     "chamfer_pct": 100 * err["chamfer_rel_diagonal"] if err.get("chamfer_rel_diagonal") else None,
                     "status": rep["status"]}
        if kind == "video":
            (info,) = json.loads((tmp / "ws_video" / "sfm" / "video.json").read_text())["videos"]
            out[kind]["kept_frames"] = info["kept"]
            out[kind]["blurred_kept"] = len(set(info["kept_frames"]) & blurred)
    return out


def video_speed(tmp: Path) -> dict:
    import av
    import psutil

    from stages.sfm import video

    rng = np.random.default_rng(0)
    base = (rng.random((1200, 4000, 3)) * 255).astype(np.uint8)
    import cv2

    base = cv2.GaussianBlur(base, (0, 0), 12.0)  # texture a 160 px probe still sees
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    out = {}
    for seconds in (20, 60):
        path = tmp / f"pan_{seconds}s.mp4"
        with av.open(str(path), "w") as c:
            s = c.add_stream("libx264", rate=30)
            s.width, s.height, s.pix_fmt = 1920, 1080, "yuv420p"
            s.options = {"preset": "ultrafast", "crf": "23"}
            n = 30 * seconds
            for k in range(n):
                x = int((4000 - 1920) * k / max(n - 1, 1))
                for pkt in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(base[60:1140, x:x + 1920]), format="rgb24")):
                    c.mux(pkt)
            for pkt in s.encode():
                c.mux(pkt)
        proc = psutil.Process()
        rss0 = proc.memory_info().rss
        peak = [rss0]
        import threading

        stop = threading.Event()

        def watch():
            while not stop.is_set():
                peak[0] = max(peak[0], proc.memory_info().rss)
                time.sleep(0.05)

        th = threading.Thread(target=watch, daemon=True)
        th.start()
        t = time.perf_counter()
        _, info = video.extract(path, tmp / f"frames_{seconds}", 0, 150, log=lambda s: None)
        elapsed = time.perf_counter() - t
        stop.set()
        th.join()
        out[f"{seconds}s"] = {"frames": info["frames"], "kept": info["kept"], "seconds": round(elapsed, 1),
                              "seconds_per_minute": round(elapsed * 60 / seconds, 1),
                              "peak_rss_growth_mb": round((peak[0] - rss0) / 2 ** 20, 1)}
    return out


def main(argv=None) -> None:
    which = (argv if argv is not None else sys.argv[1:]) or ["heic", "dng", "video-speed", "video-sample"]
    data = json.loads(OUT.read_text()) if OUT.exists() else {}
    for name in which:
        with tempfile.TemporaryDirectory() as tmp:
            fig = {"heic": heic, "dng": dng, "video-speed": video_speed, "video-sample": video_sample}[name](Path(tmp))
        fig["measured"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        data[name] = fig
        print(name, json.dumps(fig), flush=True)
        OUT.write_text(json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
