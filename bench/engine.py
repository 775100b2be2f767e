"""The NeRF engine's throughput alone and beside a busy neighbour (issue 15): training steps/s and
samples/s (forward + backward), render-only rays/s (colour, and the depth stage's render: both depths and
the surface normal), on the sample's rays at the balanced preset's grid, for each thread policy.

    python -m bench.engine            # writes bench/engine.json; `python -m bench.run --report-only` adds
                                      # its table to BENCHMARKS.md

Each measurement runs in its own process (the OpenMP wait policy is read when torch loads), with or
without one busy-loop process beside it; timings are only compared within one run of this script.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "bench" / "runs" / "engine"
OUT = ROOT / "bench" / "engine.json"


def prepare() -> Path:
    """The sample's rays (24 views 400x300, masks, true poses), made once."""
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from scenes.synth import SynthOptions, render_scene

    data = WORK / "data"
    if not (data / "transforms.json").exists():
        render_scene("turntable", data, SynthOptions(), progress=False)
    ws = WORK / "ws"
    reconstruct(RunInputs(image_dir=data / "images", mask_dir=data / "masks", poses=data / "transforms.json"),
                ws, load_config("balanced"), until="rays", log=lambda s: None)
    return ws


def measure(ws: Path, steps: int, threads: int) -> dict:
    """In this process: `steps` training steps at the finest level, then one held-out view rendered."""
    import dataclasses

    import numpy as np
    import torch

    from pipeline.config import load_config
    from stages.nerf.kernels import status as kernels_status
    from stages.nerf.data import load_views
    from stages.rays.split import holdout_split
    from stages.nerf.model import render_views
    from stages.nerf.trainer import Trainer

    torch.set_num_threads(threads)
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    train_n, held_n = holdout_split([c["name"] for c in cams], 8)
    by = {c["name"]: c for c in cams}
    train = load_views(ws / "rays", cams, train_n, "cpu", True)
    held = load_views(ws / "rays", cams, held_n, "cpu", True)
    # one level, no growth or SH checks: every step costs the same, so steps/s is the engine's figure
    cfg = dataclasses.replace(load_config("balanced").nerf, max_steps=10**9, time_budget_s=1e9,
                              coarse_to_fine_levels=1, upsample_at=[], sh_check_at=[], eval_every=10**9)
    t = Trainer(cfg, train, held, [by[n] for n in train_n], np.asarray(scene["aabb_norm"]), True,
                torch.device("cpu"), lambda s: None)
    for _ in range(20):  # warm-up: the occupancy grid carves out empty space
        t.update_occupancy()
        t.train_step()
    samples, t0 = 0.0, time.perf_counter()
    for i in range(steps):
        if i % cfg.occupancy_every == 0:
            t.update_occupancy()
        r = t.train_step()
        samples += r[1] * cfg.batch_rays
    train_s = time.perf_counter() - t0
    one = load_views(ws / "rays", cams, held_n[:1], "cpu", True)
    t0 = time.perf_counter()
    with torch.no_grad():
        render_views(t.model.eval(), one, t.background(), chunk=cfg.render_chunk)
    render_s = time.perf_counter() - t0
    # as the depth stage renders: both depths, and the density's normal where the ray meets the surface
    from stages.nerf.model import render_view_outputs

    t0 = time.perf_counter()
    render_view_outputs(t.model.eval(), one.origins, one.directions, one.near_far, t.background(),
                        cfg.render_chunk, normals=True)
    depth_s = time.perf_counter() - t0
    return {"steps_per_s": steps / train_s, "train_samples_per_s": samples / train_s,
            "train_rays_per_s": steps * cfg.batch_rays / train_s, "render_rays_per_s": len(one) / render_s,
            "depth_rays_per_s": len(one) / depth_s,
            "resolution": list(t.model.res), "batch_rays": cfg.batch_rays, "kernels_status": kernels_status()}


def _busy():
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3,
                    help="every case this many times, the order reversed each round; each figure is the median")
    ap.add_argument("--measure", nargs=2, help=argparse.SUPPRESS)  # internal: WS THREADS
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(Path(args.measure[0]), args.steps, int(args.measure[1]))))
        return 0
    ws = prepare()
    # before (the torch path, spinning threads), each change alone, and after; quiet and beside a busy process
    cases = [(kern, wait, threads, load)
             for kern, wait, threads in (("torch", "ACTIVE", 2), ("torch", "PASSIVE", 2), ("fused", "ACTIVE", 2),
                                         ("fused", "PASSIVE", 2), ("fused", "PASSIVE", 1))
             for load in (0, 1)]
    runs = {c: [] for c in cases}
    for rnd in range(args.rounds):
        # the machine's speed drifts within minutes: rounds in alternating order, medians over rounds
        for kern, wait, threads, load in (cases if rnd % 2 == 0 else cases[::-1]):
            env = dict(os.environ, OMP_WAIT_POLICY=wait, PIPELINE_KERNELS=kern)
            busy = _busy() if load else None
            try:
                out = subprocess.run([sys.executable, "-m", "bench.engine", "--steps", str(args.steps),
                                      "--measure", str(ws), str(threads)], env=env, cwd=ROOT, capture_output=True,
                                     text=True, check=True)
            finally:
                if busy is not None:
                    busy.kill()
            row = json.loads(out.stdout.strip().splitlines()[-1])
            print(json.dumps(dict(row, kernels=kern, omp_wait_policy=wait, threads=threads, busy_neighbours=load,
                                  round=rnd)), flush=True)
            runs[(kern, wait, threads, load)].append(row)
    rows = []
    for (kern, wait, threads, load), got in runs.items():
        figures = {k: float(np.median([g[k] for g in got])) for k in got[0] if k.endswith("_per_s")}
        rows.append(dict(got[-1], **figures, kernels=kern, omp_wait_policy=wait, threads=threads,
                         busy_neighbours=load, rounds=len(got),
                         train_samples_per_s_range=[min(g["train_samples_per_s"] for g in got),
                                                    max(g["train_samples_per_s"] for g in got)]))
    OUT.write_text(json.dumps({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(),
                               "steps": args.steps, "rounds": args.rounds, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
