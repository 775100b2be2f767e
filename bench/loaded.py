"""The built-in sample as `make reconstruct` runs it (SfM poses, balanced preset), once on a quiet machine
and once beside one busy-loop process (issue 15): the same photos and config must give the same mesh
whatever else the machine does.

    python -m bench.loaded            # writes bench/loaded.json; `python -m bench.run --report-only` adds
                                      # its table to BENCHMARKS.md

Each run is a fresh workspace through the CLI, in this order, timings compared only within one run of
this script.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "bench" / "runs" / "loaded"
OUT = ROOT / "bench" / "loaded.json"


def run_once(ws: Path, busy: bool) -> dict:
    shutil.rmtree(ws, ignore_errors=True)
    neighbour = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    t0 = time.perf_counter()
    try:
        subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", "--out", str(ws)], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    finally:
        if neighbour is not None:
            neighbour.kill()
    wall = time.perf_counter() - t0
    rep = json.loads((ws / "report.json").read_text())
    err = rep["mesh"].get("error", {})
    return {"busy_neighbours": int(busy), "wall_seconds": round(wall, 1),
            "stage_seconds": {k: v["seconds"] for k, v in rep["stages"].items()},
            "nerf_steps": rep["nerf"].get("steps"), "nerf_stopped_by": rep["nerf"].get("stopped_by"),
            "holdout_psnr_db": rep["nerf"].get("holdout_psnr_db"), "fscore": err.get("fscore"),
            "chamfer_rel_diagonal": err.get("chamfer_rel_diagonal"), "faces": rep["mesh"].get("faces"),
            "mesh_sha256": hashlib.sha256((ws / "mesh" / "mesh.ply").read_bytes()).hexdigest(),
            "cameras_sha256": hashlib.sha256((ws / "rays" / "cameras.json").read_bytes()).hexdigest()}


def main() -> int:
    rows = []
    for busy in (False, True):
        row = run_once(WORK / ("busy" if busy else "quiet"), busy)
        print(json.dumps(row), flush=True)
        rows.append(row)
    OUT.write_text(json.dumps({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
