"""Issue 17's batch figure: four small folders on a local two-worker Ray cluster against the same four
run one by one (each in its own process, as `python -m pipeline reconstruct` would), the same meshes?

    python -m bench.batch [--folders 4] [--views 12] [--size 240 180] [--preset tiny]

Writes bench/batch.json (wall seconds each way, per folder whether the meshes agree and how far apart
their vertices are); bench/report.py puts the table into BENCHMARKS.md.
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

OUT = ROOT / "bench" / "batch.json"
WORK = ROOT / "bench" / "runs" / "batch"


def compare(a: Path, b: Path) -> dict:
    """Two mesh.ply files: the same faces, and the largest vertex distance over the diagonal."""
    from pipeline.evaluate import load_geometry

    (va, fa), (vb, fb) = load_geometry(a), load_geometry(b)
    same_faces = va.shape == vb.shape and np.array_equal(fa, fb)
    gap = float(np.abs(va - vb).max()) / float(np.linalg.norm(np.ptp(va, axis=0))) if same_faces else None
    return {"faces": int(len(fa)), "same_faces": bool(same_faces), "max_vertex_gap_rel": gap,
            "same_bytes": a.read_bytes() == b.read_bytes()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folders", type=int, default=4)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, nargs=2, default=(240, 180))
    ap.add_argument("--preset", default="tiny")
    args = ap.parse_args(argv)
    from scenes.synth import SynthOptions, render_scene

    data = WORK / "data"
    folders = []
    for i in range(args.folders):
        f = data / f"part{i}"
        if not (f / "transforms.json").exists():
            shutil.rmtree(f, ignore_errors=True)
            render_scene("turntable", f, SynthOptions(views=args.views, width=args.size[0], height=args.size[1],
                                                      seed=i), progress=False)
        folders.append(f)
    sets = ["mesh.marker_size_mm=50"]
    py = sys.executable
    one, ray_out = WORK / "one_by_one", WORK / "ray"
    for d in (one, ray_out):
        shutil.rmtree(d, ignore_errors=True)
    t = time.perf_counter()
    for f in folders:  # each its own process, serially
        subprocess.run([py, "-m", "pipeline", "batch", str(f), "--out", str(one), "--no-ray", "--preset", args.preset,
                        *[x for s in sets for x in ("--set", s)]], check=True, cwd=ROOT, capture_output=True)
    serial_s = time.perf_counter() - t
    t = time.perf_counter()
    subprocess.run([py, "-m", "pipeline", "batch", *map(str, folders), "--out", str(ray_out), "--workers", "2",
                    "--preset", args.preset, *[x for s in sets for x in ("--set", s)]], check=True, cwd=ROOT,
                   capture_output=True)
    ray_s = time.perf_counter() - t
    rows = json.loads((ray_out / "batch.json").read_text())["folders"]
    result = {"folders": args.folders, "views": args.views, "size": list(args.size), "preset": args.preset,
              "one_by_one_seconds": round(serial_s, 1), "ray_two_workers_seconds": round(ray_s, 1),
              "ray_status": [r["status"] for r in rows],
              "meshes": {f.name: compare(one / f.name / "mesh" / "mesh.ply", ray_out / f.name / "mesh" / "mesh.ply")
                         for f in folders},
              "date": time.strftime("%Y-%m-%d %H:%M")}
    OUT.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
