"""DTU scan65 with its masks, without them, and with the automatic ones (issue 37's target: the run
without masks within 1 dB of the run with them, both scored on the masks' pixels of the photos).

    python -m bench.dtu_masks [VARIANT ...]     # writes bench/dtu_masks.json, prints the table

Variants (the product's defaults at the balanced preset, the true cameras, every 8th photo held out):
``user`` the capture's own masks; ``none`` no masks (the field learns the background, the mvs depths
are fused); ``auto`` no masks given, ``rays.mask_source=auto``. Each held-out render (nerf/holdout) is
scored against the photo on the pixels of DTU's mask; the automatic masks are scored against DTU's
masks (IoU on every photo: a real capture whose true silhouettes are known).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from bench.registry import BENCH, SCENES, WORK
from bench.run import prepare_scene
from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from vision import segmentation as seg

VARIANTS = {"user": ([], True), "none": ([], False), "auto": (["rays.mask_source=auto"], False)}


def score(ws: Path, image_dir: Path, mask_dir: Path) -> dict:
    import cv2

    sq, n, per = 0.0, 0, {}
    for png in sorted((ws / "nerf" / "holdout").glob("*.png")):
        pair = cv2.imread(str(png)).astype(np.float64) / 255.0
        photo = cv2.imread(str(image_dir / (png.stem + ".png")))
        mask = cv2.imread(str(mask_dir / (png.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if photo is None or mask is None or pair.shape[1] != 2 * photo.shape[1]:
            continue
        W = photo.shape[1]
        m = mask > 127
        d = pair[:, :W][m] - photo.astype(np.float64)[m] / 255.0
        per[png.stem] = round(-10 * np.log10(float((d * d).mean())), 3)
        sq, n = sq + float((d * d).sum()), n + d.size
    out = {"psnr_heldout_on_mask_db": round(-10 * np.log10(sq / n), 3) if n else None, "per_photo": per}
    made_here = json.loads((ws / "rays" / "rays.json").read_text())["masks"]["source"] == "auto"
    if made_here and (ws / "rays" / "masks").is_dir():
        ious = []
        for p in sorted((ws / "rays" / "masks").glob("*.png")):
            truth = cv2.imread(str(mask_dir / p.name[:-4]), cv2.IMREAD_GRAYSCALE)
            made = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if truth is not None:
                ious.append(seg.iou(made > 127, truth > 127))
        if ious:
            out.update(mask_iou_median=round(float(np.median(ious)), 4), mask_iou_min=round(float(np.min(ious)), 4))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    scene = SCENES["dtu65"]
    prep = prepare_scene(scene)
    path = BENCH / "dtu_masks.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    rows = out.get("variants", {})
    for name in argv or list(VARIANTS):
        overrides, with_masks = VARIANTS[name]
        ws = WORK / "dtu65" / f"masks-{name}"
        t0 = time.perf_counter()
        report = reconstruct(RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"] if with_masks else None,
                                       poses=prep["poses"], holdout=prep["holdout"]), ws,
                             load_config("balanced", overrides=list(scene.overrides) + overrides), log=lambda s: None)
        nerf = report.get("nerf", {})
        rows[name] = {"overrides": overrides, "user_masks": with_masks, "seconds": round(time.perf_counter() - t0, 1),
                      "psnr_heldout_db": nerf.get("holdout_psnr_db"), "psnr_train_db": nerf.get("train_psnr_db"),
                      "nerf_steps": nerf.get("steps"), "status": report.get("status"),
                      **score(ws, Path(prep["image_dir"]), Path(prep["mask_dir"]))}
        r = rows[name]
        print(f"{name}: held-out PSNR on the masks' pixels {r['psnr_heldout_on_mask_db']} dB "
              f"(whole photo {r['psnr_heldout_db']}), mask IoU {r.get('mask_iou_median')}, {r['seconds']} s", flush=True)
    out.update({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "config": "balanced", "variants": rows})
    path.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
