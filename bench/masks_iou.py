"""How right are the automatic masks on real photos? (issue 37 item 1)

    python -m bench.masks_iou [SCENE ...]      # writes bench/masks.json, prints the table

For each robovision suite capture: the rays stage as the suite's field rows run it (true cameras,
``rays.downscale=4``) with ``rays.mask_source=auto``, then each photo's mask against the reference cloud
projected into it (its points splatted at their spacing, closed and filled: the object's silhouette as
the reference sees it), on the photo's real pixels (not the undistortion's padding). The reference covers the object alone, so the stand it sits on and the table are
background here, as they are for the Chamfer figure. A montage of masks over photos goes to
bench/plots/masks_<scene>.jpg.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from bench.registry import BENCH, SCENES, SUITE_SCENES, WORK
from bench.run import prepare_scene
from pipeline.config import load_config
from pipeline.evaluate import load_geometry, reference_silhouette
from pipeline.runner import RunInputs, reconstruct
from vision import segmentation as seg

OVERRIDES = ["rays.downscale=4", "rays.mask_source=auto"]


def montage(rays_dir, cams, refs, path, cols: int = 6):
    import cv2

    tiles = []
    for c, ref in zip(cams, refs):
        img = cv2.imread(str(rays_dir / "images" / (c["name"] + ".png")))
        m = cv2.imread(str(rays_dir / "masks" / (c["name"] + ".png")), cv2.IMREAD_GRAYSCALE)
        over = img.astype(np.float32)
        if m is not None:
            over[m > 127] = 0.5 * over[m > 127] + 0.5 * np.array([40, 200, 40])
        edge = cv2.morphologyEx(ref.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        over[edge] = (0, 0, 255)
        tiles.append(cv2.resize(np.clip(over, 0, 255).astype(np.uint8), (200, 160), interpolation=cv2.INTER_AREA))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, 0), [cv2.IMWRITE_JPEG_QUALITY, 85])


def measure(name: str) -> dict:
    import cv2

    scene = SCENES[name]
    prep = prepare_scene(scene)
    ws = WORK / name / "masks-study"
    t0 = time.perf_counter()
    reconstruct(RunInputs(image_dir=prep["image_dir"], poses=prep["poses"]), ws,
                load_config("balanced", overrides=list(scene.overrides) + OVERRIDES), until="rays",
                log=lambda s: None)
    seconds = time.perf_counter() - t0
    reference, _ = load_geometry(prep["truth_mesh"])
    rays_dir = ws / "rays"
    cams = json.loads((rays_dir / "cameras.json").read_text())
    record = json.loads((rays_dir / "rays.json").read_text())["masks"]
    refs, ious, recalls = [], [], []
    valid = np.load(rays_dir / "valid.npy", mmap_mode="r")
    for c in cams:
        ref = reference_silhouette(reference, np.asarray(c["K"]), np.asarray(c["c2w_world"]), c["height"], c["width"])
        refs.append(ref)
        m = cv2.imread(str(rays_dir / "masks" / (c["name"] + ".png")), cv2.IMREAD_GRAYSCALE)
        # padding (no photo behind it) is marked object so that no stage carves it; it is not judged
        real = np.asarray(valid[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"]) > 0
        ref &= real
        if m is not None:
            m = np.where(real, m, 0)
        ious.append(seg.iou(m > 127, ref) if m is not None else 0.0)
        recalls.append(float((m[ref] > 127).mean()) if m is not None and ref.any() else 0.0)
    montage(rays_dir, cams, refs, BENCH / "plots" / f"masks_{name}.jpg")
    return {"source": record.get("source"), "iou_median": round(float(np.median(ious)), 4),
            "iou_min": round(float(np.min(ious)), 4), "iou": [round(x, 4) for x in ious],
            "reference_covered_median": round(float(np.median(recalls)), 4),
            "object_fraction_median": round(float(np.median([v.get("object_fraction", 0) for v in record.get("views", [])])), 4),
            "dropped": record.get("dropped"), "mask_seconds": record.get("seconds"),
            "rays_seconds": round(seconds, 1)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = argv or SUITE_SCENES
    path = BENCH / "masks.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    rows = out.get("captures", {})
    for name in names:
        rows[name] = r = measure(name)
        print(f"{name}: IoU median {r['iou_median']:.3f}, worst {r['iou_min']:.3f}, reference covered "
              f"{r['reference_covered_median']:.3f}, dropped {r['dropped']}, "
              f"{r['mask_seconds']} s", flush=True)
    out.update({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "config": "balanced + " + " ".join(OVERRIDES),
                "captures": rows})
    path.write_text(json.dumps(out, indent=1))
    all_iou = [x for r in rows.values() for x in r["iou"]]
    print(f"suite: median IoU {np.median([r['iou_median'] for r in rows.values()]):.3f}, "
          f"photos >= 0.85: {np.mean(np.array(all_iou) >= 0.85):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
