"""SfM's cameras against the truth, with and without the refinement after mapping (stages/sfm/refine.py),
side by side in one run: every set with true cameras that SfM registers (the sample, fountain x4,
Herz-Jesus x4, temple, DTU scan65, the eight robovision captures). The sfm stage only, balanced preset.

    python -m bench.sfm_accuracy [SCENE ...]

Writes bench/sfm_accuracy.json; the figures are quoted in docs/notes.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from bench.run import SCENES, WORK, job_config, prepare_scene
from vision.cameras import load_transforms_json
from pipeline.runner import RunInputs, reconstruct

OUT = ROOT / "bench" / "sfm_accuracy.json"
SCENES.setdefault("herz-jesus", dataclasses.replace(SCENES["fountain"], name="herz-jesus",
                                                     folder="strecha_Herz-Jesus-P8_x4"))
DEFAULT = ["sample", "fountain", "herz-jesus", "temple", "dtu65"] + sorted(s for s in SCENES if s.startswith("rv-"))
VARIANTS = {"mapped": ["sfm.refine_keypoints=false", "sfm.outlier_rounds=0"],  # COLMAP's model as it maps it
            "refined": []}


def run_one(name: str, variant: str) -> dict:
    import pycolmap

    scene = SCENES[name]
    prep = prepare_scene(scene)
    job = {"scene": name, "method": "ours-sfm", "preset": "balanced", "budget_s": None, "overrides": []}
    cfg, _ = job_config(scene, job, VARIANTS[variant])
    ws = WORK / "sfm" / f"{name}-{variant}"
    t = time.perf_counter()
    report = reconstruct(RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"], truth=prep["poses"]),
                         ws, cfg, until="sfm", log=lambda s: None)
    sfm, pe = report["sfm"], report["sfm"].get("pose_error", {})
    cam = next(iter(pycolmap.Reconstruction(str(ws / "sfm" / "sparse" / "0")).cameras.values()))
    true = load_transforms_json(prep["poses"])[0]
    true_focal = true.K[0, 0] * cam.width / true.width
    return {"scene": name, "variant": variant, "registered": sfm["images_registered"], "photos": sfm["images_total"],
            "points": sfm["points"], "reprojection_error_px": sfm["reprojection_error_px"],
            "rotation_error_deg_median": pe.get("rotation_error_deg_median"),
            "centre_error_rel_median": pe.get("center_error_rel_median"),
            "centre_error_rel_max": pe.get("center_error_rel_max"),
            "focal_error_pct": 100 * (float(cam.params[0]) / true_focal - 1),
            "refinement": sfm.get("refinement"), "sfm_seconds": round(time.perf_counter() - t, 1)}


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or DEFAULT
    rows = []
    for name in names:
        for variant in VARIANTS:
            try:
                row = run_one(name, variant)
            except Exception as e:  # a set SfM cannot register is a row, not the end of the run
                row = {"scene": name, "variant": variant, "error": f"{type(e).__name__}: {e}"}
            print(json.dumps(row), flush=True)
            rows.append(row)
    ok = [r for r in rows if "error" not in r]
    summary = {}
    for variant in VARIANTS:
        sel = [r for r in ok if r["variant"] == variant]
        if sel:
            summary[variant] = {k: float(np.median([r[k] for r in sel])) for k in
                                ("rotation_error_deg_median", "centre_error_rel_median", "reprojection_error_px")}
            summary[variant]["abs_focal_error_pct"] = float(np.median([abs(r["focal_error_pct"]) for r in sel]))
    OUT.write_text(json.dumps({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "summary_medians": summary,
                               "rows": rows}, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
