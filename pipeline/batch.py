"""``python -m pipeline batch FOLDER... --out DIR``: many photo folders (a shelf of parts), each into its
own workspace ``DIR/<folder name>`` with its own cache, on Ray when it is installed: a local Ray
instance by default, ``--ray-address`` for a cluster, ``--no-ray`` for one folder after the other.

Ray owns placement and retries: each folder is one task (``max_retries``), and a task that is retried
after its worker died resumes from the stages its first try finished (the workspace cache; a stage's
files are written to a temporary name and renamed, and the workspace lock is an flock the OS releases
with the dead process). ``DIR/batch.json`` holds one row per folder, rewritten as each one ends.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from stages.base import RunInputs

from .config import load_config
from .inputs import photo_inputs

MAX_RETRIES = 3
"""Ray retries of a folder whose worker died (a failure of the pipeline itself is not retried)."""


def folder_inputs(folder: Path):
    """RunInputs for a photo folder as `reconstruct` takes it; a ``transforms.json`` in the folder is
    its known cameras (as ``--poses``)."""
    image_dir, mask_dir = photo_inputs(folder)
    poses = folder / "transforms.json"
    return RunInputs(image_dir=image_dir, mask_dir=mask_dir, poses=poses if poses.is_file() else None)


def workspace_names(folders: list[Path]) -> list[str]:
    """One workspace name per folder: its name ("scan/images" is "scan"), made unique with _2, _3."""
    names, seen = [], {}
    for f in folders:
        r = Path(f).resolve()
        base = r.parent.name if r.name.lower() == "images" else r.name
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    return names


def reconstruct_folder(folder: str, workspace: str, preset: str, sets: list[str], threads: int | None = None) -> dict:
    """One folder through the whole pipeline; a row for batch.json (a failure is a row, not an exception)."""
    import torch

    from .runner import PipelineError, reconstruct

    if threads:
        torch.set_num_threads(int(threads))
    t = time.perf_counter()
    row = {"folder": str(folder), "workspace": str(workspace), "pid": os.getpid()}
    try:
        cfg = load_config(preset, overrides=list(sets))
        report = reconstruct(folder_inputs(Path(folder)), Path(workspace), cfg, log=lambda s: None)
        mesh = report.get("mesh", {})
        row.update({"status": report.get("status"), "faces": mesh.get("faces"), "watertight": mesh.get("watertight"),
                    "units": mesh.get("units"), "stages_cached": [k for k, v in report.get("stages", {}).items()
                                                                  if v.get("cached")]})
    except PipelineError as e:
        row.update({"status": "failed", "error": str(e)})
    except Exception as e:  # one bad folder must not end the shelf's batch; its row says what happened
        row.update({"status": "failed", "error": f"{type(e).__name__}: {e}"})
    row["seconds"] = round(time.perf_counter() - t, 2)
    return row


def _write(out: Path, rows: dict, meta: dict) -> None:
    tmp = out / "batch.json.tmp"
    tmp.write_text(json.dumps({**meta, "folders": [rows[k] for k in sorted(rows)]}, indent=1))
    os.replace(tmp, out / "batch.json")


def run_batch(folders: list[Path], out: Path, preset: str = "balanced", sets: list[str] | None = None,
              use_ray: bool = True, address: str | None = None, workers: int | None = None, log=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sets = list(sets or [])
    load_config(preset, overrides=sets)  # a bad preset or --set fails here, before any work starts
    for f in folders:
        if not Path(f).is_dir():
            raise ValueError(f"{f} is not a folder of photos")
    jobs = [(str(Path(f).resolve()), str((out / n).resolve())) for f, n in zip(folders, workspace_names(folders))]
    ray = None
    if use_ray:
        try:
            import ray
        except ImportError:
            log("[batch] Ray is not installed (pip install ray): the folders run one after the other")
    meta = {"preset": preset, "sets": sets, "engine": "ray" if ray else "serial", "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    rows: dict = {}
    if ray is None:
        for i, (folder, ws) in enumerate(jobs):
            log(f"[batch] {i + 1}/{len(jobs)} {folder}")
            rows[i] = reconstruct_folder(folder, ws, preset, sets)
            _write(out, rows, meta)
    else:
        started_here = not ray.is_initialized()
        if started_here:
            kw = {"address": address} if address else {"num_cpus": workers or os.cpu_count()}
            ray.init(include_dashboard=False, log_to_driver=False, **kw)
        meta["ray"] = {"address": address or "local", "cpus": ray.cluster_resources().get("CPU")}
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(reconstruct_folder)
        try:
            refs = {task.remote(folder, ws, preset, sets, 1): i for i, (folder, ws) in enumerate(jobs)}
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = refs[ref]
                    try:
                        rows[i] = ray.get(ref)
                    except Exception as e:  # retries exhausted (the worker kept dying)
                        rows[i] = {"folder": jobs[i][0], "workspace": jobs[i][1], "status": "failed",
                                   "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
                    log(f"[batch] {len(rows)}/{len(jobs)} {rows[i]['status']}: {jobs[i][0]}")
                    _write(out, rows, meta)
        finally:
            if started_here:
                ray.shutdown()
    meta["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    _write(out, rows, meta)
    return {**meta, "folders": [rows[k] for k in sorted(rows)]}
