"""`make bench-scale`: how each stage's time and memory grow with the photos (issue 17 item 1).

    python -m bench.scale [--views 25 50 100 200] [--size 320 240] [--preset tiny]

The synthetic turntable rendered at each view count (its true cameras as --poses, so SfM only
triangulates), the whole pipeline in a fresh workspace, once as configured and once with
depth.view_selection; per stage the seconds it computed and the process's peak memory, against
photos x pixels, with the fitted exponent (slope of log seconds on log photos x pixels). Writes
bench/scale.json and bench/plots/scale.png; bench/report.py puts the table into BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

OUT = ROOT / "bench" / "scale.json"
WORK = ROOT / "bench" / "runs" / "scale"
STAGES = ("sfm", "rays", "mvs", "nerf", "depth", "fuse", "mesh")


def run_one(views: int, size: tuple[int, int], preset: str, sets: list[str]) -> dict:
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from scenes.synth import SynthOptions, render_scene

    photos = WORK / "data" / f"turntable-{views}-{size[0]}x{size[1]}"
    if not (photos / "transforms.json").exists():
        render_scene("turntable", photos, SynthOptions(views=views, width=size[0], height=size[1]), progress=False)
    tag = "+".join(s.split("=")[0].split(".")[-1] for s in sets) or "default"
    ws = WORK / f"{views}-{size[0]}x{size[1]}-{preset}-{tag}"
    shutil.rmtree(ws, ignore_errors=True)
    run = RunInputs(image_dir=photos / "images", mask_dir=photos / "masks", poses=photos / "transforms.json",
                    truth=photos / "transforms.json", truth_mesh=photos / "ground_truth.ply")
    t = time.perf_counter()
    rep = reconstruct(run, ws, load_config(preset, overrides=["mesh.marker_size_mm=50"] + sets), log=lambda s: None)
    st = rep["stages"]
    err = rep["mesh"].get("error", {})
    return {"views": views, "width": size[0], "height": size[1], "preset": preset, "sets": sets,
            "megapixels": views * size[0] * size[1] / 1e6, "wall_seconds": round(time.perf_counter() - t, 1),
            "seconds": {k: st[k].get("compute_seconds", st[k].get("seconds")) for k in STAGES if k in st},
            "peak_rss_mb": {k: st[k].get("peak_rss_mb") for k in STAGES if k in st},
            "depth_views": rep["depth"].get("views"), "fscore": err.get("fscore"),
            "chamfer_rel_diagonal": err.get("chamfer_rel_diagonal"), "holdout_psnr_db": rep["nerf"].get("holdout_psnr_db")}


def exponents(rows: list[dict]) -> dict:
    """Per stage, the slope of log seconds on log megapixels (least squares)."""
    out = {}
    x = np.log([r["megapixels"] for r in rows])
    for k in STAGES:
        y = [r["seconds"].get(k) for r in rows]
        if len(rows) >= 2 and all(v and v > 0 for v in y):
            out[k] = round(float(np.polyfit(x, np.log(y), 1)[0]), 2)
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(res["variants"]), figsize=(5.5 * len(res["variants"]), 4), squeeze=False)
    for ax, (name, v) in zip(axes[0], res["variants"].items()):
        mp = [r["megapixels"] for r in v["rows"]]
        for k in STAGES:
            ys = [r["seconds"].get(k) for r in v["rows"]]
            if all(y and y > 0 for y in ys):
                ax.loglog(mp, ys, "o-", label=f"{k} (exp {v['exponents'].get(k, float('nan')):.2f})")
        ax.set_xlabel("photos x pixels (MP)")
        ax.set_ylabel("seconds")
        ax.set_title(name)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[25, 50, 100, 200])
    ap.add_argument("--size", type=int, nargs=2, default=[320, 240])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: one case in its own process (its own peak memory)
    args = ap.parse_args(argv)
    if args.one:
        c = json.loads(args.one)
        print(json.dumps(run_one(c["views"], tuple(c["size"]), c["preset"], c["sets"])))
        return 0
    variants = {"as configured": [], "depth.view_selection": ["depth.view_selection=true"]}
    res = {"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "preset": args.preset, "size": args.size, "variants": {}}
    for name, sets in variants.items():
        rows = []
        for n in args.views:
            case = json.dumps({"views": n, "size": args.size, "preset": args.preset, "sets": sets})
            done = subprocess.run([sys.executable, "-m", "bench.scale", "--one", case], cwd=ROOT, check=True,
                                  capture_output=True, text=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            print(json.dumps(row), flush=True)
            rows.append(row)
        res["variants"][name] = {"sets": sets, "rows": rows, "exponents": exponents(rows)}
        OUT.write_text(json.dumps(res, indent=1))
    plot(res, ROOT / "bench" / "plots" / "scale.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
