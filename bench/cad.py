"""The CAD deliverable, measured (issue 16): `--cad` on the built-in sample (with and without
mesh.planes.flatten) and on a robovision capture, each from the bench's cached workspace (only the
mesh stage reruns; without one, from its own last run's, or from the photos), then FreeCAD 0.20 (Debian's freecadcmd) turning mesh_cad.stl into a solid and
reading mesh.step, with seconds; flatness of the sample's true planes by bench/planarity.py.

    python -m bench.cad          (after `make bench` has made the workspaces)

Writes bench/cad.json; bench/report.py puts its table into BENCHMARKS.md.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from bench.run import SCENES, WORK, prepare_scene
from pipeline.__main__ import cad_sets

OUT = ROOT / "bench" / "cad.json"
CASES = [("sample", "loaded/quiet", []), ("sample", "loaded/quiet", ["mesh.planes.flatten=false"]),
         ("rv-2016_10_25__12_12_50", "rv-2016_10_25__12_12_50/ours-balanced", [])]
"""(scene, workspace under bench/runs to start from, overrides). The sample is `make reconstruct`'s own
(bench.loaded's quiet run, through the CLI: SfM cameras, ArUco scale); the capture has its true cameras."""


def freecad_check(stl: Path, step: Path | None) -> dict:
    exe = shutil.which("freecadcmd")
    if exe is None:
        return {"skipped": "freecadcmd not installed (Debian package freecad-python3)"}
    out = stl.parent / "freecad_check.json"
    env = dict(os.environ, FC_STL=str(stl), FC_OUT=str(out))
    if step is not None and step.exists():
        env["FC_STEP"] = str(step)
    t = time.perf_counter()
    subprocess.run([exe, str(ROOT / "bench" / "freecad_check.py")], env=env, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=1200)
    r = json.loads(out.read_text()) if out.exists() else {"error": "freecadcmd wrote no result"}
    r["wall_seconds"] = round(time.perf_counter() - t, 1)
    return r


def planarity(ws: Path, prep: dict) -> str | None:
    res = subprocess.run([sys.executable, "-m", "bench.planarity", str(ws), str(prep["poses"]),
                          str(prep["truth_mesh"])], capture_output=True, text=True)
    lines = res.stdout.strip().splitlines()
    if not lines or not lines[-1].startswith("all planar faces"):
        return None
    six = [ln for ln in lines if ln.startswith("the six largest faces")]
    rigid = [ln for ln in lines if ln.startswith("after a rigid best fit")]
    outer = "; " + six[0].replace("the six largest faces: RMS", "the box's six outer faces") if six else ""
    return lines[-1] + outer + ("; " + rigid[0] if rigid else "")


def planes_found(mesh_report: dict) -> str:
    """Planar regions snapped: the first pass, and the last after a re-extraction ("6 / 10")."""
    planes = mesh_report.get("cleanup", {}).get("planes", {})
    second = planes.get("second_pass")
    first = str(len(planes.get("planes", [])))
    return first if second is None else f"{first} / {second['planes']}" + ("" if second["kept"] else " (not kept)")


def run_case(scene_name: str, source: str, sets: list[str]) -> dict:
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct

    src = WORK / source
    tag = "+".join(s.split("=")[0].split(".")[-1] for s in sets) or "default"
    ws = WORK / "cad" / f"{scene_name}-{tag}"
    if src.exists() or not ws.exists():
        shutil.rmtree(ws, ignore_errors=True)
        ws.mkdir(parents=True)
        for stage in ("sfm", "rays", "mvs", "nerf", "depth", "fuse", "photos"):
            if (src / stage).exists():
                shutil.copytree(src / stage, ws / stage)
    else:  # no bench workspace to start from: this one's own upstream stages, from its last run
        shutil.rmtree(ws / "mesh", ignore_errors=True)
    t = time.perf_counter()
    if scene_name == "sample":  # as a user runs it
        cmd = [sys.executable, "-m", "pipeline", "reconstruct", "--out", str(ws), "--cad"]
        for s in sets:
            cmd += ["--set", s]
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rep = json.loads((ws / "report.json").read_text())
        photos = ws / "photos"
        prep = {"poses": photos / "transforms.json", "truth_mesh": photos / "ground_truth.ply"}
    else:
        scene = SCENES[scene_name]
        prep = prepare_scene(scene)
        cfg = load_config("balanced", overrides=cad_sets(list(scene.overrides) + sets))
        run = RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"], poses=prep["poses"],
                        truth=prep["poses"], truth_mesh=prep["truth_mesh"], holdout=prep.get("holdout"))
        rep = reconstruct(run, ws, cfg, log=lambda s: None)
    mesh_s = time.perf_counter() - t
    m = rep["mesh"]
    cad = m.get("cad", {})
    row = {"scene": scene_name, "sets": sets, "mesh_stage_seconds": round(mesh_s, 1), "faces_full": m["faces"],
           "units": m["units"], "stl_check": m["stl_check"], "cad_faces": cad.get("faces"),
           "deviation_max_pct": 100 * cad.get("deviation_max_rel_diagonal", float("nan")),
           "deviation_mean_pct": 100 * cad.get("deviation_mean_rel_diagonal", float("nan")),
           "cad_stl_check": cad.get("stl_check"), "step": cad.get("step"),
           "chamfer_pct": 100 * (m.get("error", {}).get("chamfer_rel_diagonal") or float("nan")),
           "fscore": m.get("error", {}).get("fscore"),
           "planes": planes_found(m)}
    row["freecad"] = freecad_check(ws / "mesh" / "mesh_cad.stl", ws / "mesh" / "mesh.step")
    row["planarity"] = planarity(ws, prep) if scene_name == "sample" else None
    return row


def main() -> int:
    rows = []
    for case in CASES:
        row = run_case(*case)
        print(json.dumps(row, default=str), flush=True)
        rows.append(row)
    OUT.write_text(json.dumps({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
