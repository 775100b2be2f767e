"""`make bench`: speed against error on a fixed list of scenes, ours beside the baselines, on this machine.

    python -m bench.run [--list quick|standard|full] [--only SCENE ...] [--fresh]

Each job is (scene, method, preset, NeRF time budget). Jobs of one scene and method share a workspace,
so SfM and rays are computed once and every later budget reruns only nerf → mesh (their cached time
is still reported, as the time it took when computed). Results are appended to bench/results.json as
each job ends (a crash keeps the finished jobs), then bench/report.py writes BENCHMARKS.md and the plots.

Methods
  ours      the grid field, capacity sized from the scene (the product)
  ours-sfm  the same with poses recovered by SfM instead of given (pose error measured)
  ours-tv   the same tuned for held-out PSNR (total variation over the first half of 3000 steps)
  ours-tv-dist  ours-tv over 5000 steps with the distortion loss and finer voxels
  ours-tv-dist-px4  ours-tv-dist with each pixel the mean of 4 rays over its area, 4096 pixels a step, 8000 steps
            (no convergence stop): the best measured inside 600 s of training
  outside   without masks: the field forced, a small object grid with the outside grid behind it
  fixed     the same field with capacity not sized by the scene: the whole box at nerf.max_resolution
  vanilla   the seed's positional-encoding MLP NeRF, same pipeline otherwise
  sgbm      no NeRF: OpenCV StereoSGBM depth on rectified neighbouring pairs, same TSDF and mesh stages
  nerfacto  nerfstudio 1.1.5 in its own venv (bench/.venv-ns), PSNR computed by our code on its renders
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

from scenes.datasets import SHARED_DATA, load_dtu_neus, load_middlebury, load_robovision, load_strecha

from bench.registry import (
    LISTS,
    METHODS,
    RESULTS,
    SCENES,
    SUITE_METHODS,
    SUITE_SCENES,
    Scene,
    WORK,
    outputs,
)

# ------------------------------------------------------------------------------------------ scenes


def prepare_scene(scene: Scene) -> dict:
    """Photos, true cameras (transforms.json) and the reference geometry for one scene."""
    from vision.cameras import write_transforms_json
    from scenes.synth import SynthOptions, render_scene

    data = WORK / "data" / scene.name
    if scene.kind == "synthetic":
        opts = {"synthetic": SynthOptions(views=32, width=200, height=200), "sample": SynthOptions(),
                "synthetic-quick": SynthOptions(views=20, width=120, height=120)}[scene.name]
        if not (data / "transforms.json").exists():
            render_scene("turntable", data, opts, progress=False)
        return {"image_dir": data / "images", "mask_dir": data / "masks", "poses": data / "transforms.json",
                "truth_mesh": data / "ground_truth.ply"}
    folder = SHARED_DATA / scene.folder
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is absent (../shared/data not on this machine)")
    data.mkdir(parents=True, exist_ok=True)
    if scene.kind == "nerf_synthetic":
        return prepare_nerf_synthetic(folder, data)
    if scene.kind == "dtu":
        return prepare_dtu(folder, data)
    if scene.kind == "strecha":
        frames, image_dir, ref = load_strecha(folder), folder / "images", None
    elif scene.kind == "middlebury":
        frames, image_dir, ref = load_middlebury(folder), folder, None
    else:
        frames, image_dir = load_robovision(folder), folder / "undistorted_images"
        ref = folder / "reference.ply"
    tj = data / "transforms.json"
    write_transforms_json(tj, frames, prefix="")
    return {"image_dir": image_dir, "mask_dir": None, "poses": tj, "truth_mesh": ref}


def prepare_nerf_synthetic(folder: Path, data: Path) -> dict:
    """Blender-format training and held-out frames -> each frame's colour as a photo and its alpha as a
    soft mask (0-255), an OpenCV transforms.json and the held-out list, all under ``data``.

    The field's targets are then photo x mask + white x (1 - mask), which is the usual evaluation image
    (composited on white) to the 8-bit rounding. A mask thresholded at alpha 0.5 instead turned the
    object's anti-aliased rim to white or to its full colour, in the training targets and in the
    held-out images alike: the chair at 2000 steps read 32.41 dB held-out against 33.31 dB like this."""
    import cv2

    from vision.cameras import Frame, write_transforms_json

    images, masks = data / "images", data / "masks"
    stamp = data / "soft-alpha"
    if not stamp.exists():  # photos and masks from before the soft masks
        shutil.rmtree(images, ignore_errors=True)
        shutil.rmtree(masks, ignore_errors=True)
    images.mkdir(exist_ok=True)
    masks.mkdir(exist_ok=True)
    frames, held = [], []
    for split in ("train", "test"):
        meta = json.loads((folder / f"transforms_{split}.json").read_text())
        for fr in meta["frames"]:
            src = folder / (fr["file_path"].lstrip("./") + ".png")
            name = f"{split}_{src.stem}.png"
            rgba = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            h, w = rgba.shape[:2]
            if not (images / name).exists():
                cv2.imwrite(str(images / name), rgba[..., :3])
                cv2.imwrite(str(masks / name), rgba[..., 3])
            f = 0.5 * w / np.tan(0.5 * float(meta["camera_angle_x"]))
            K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
            c2w = np.asarray(fr["transform_matrix"], dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
            frames.append(Frame(name=name, K=K, width=w, height=h, c2w=c2w))
            if split == "test":
                held.append(name)
    stamp.touch()
    tj = data / "transforms.json"
    write_transforms_json(tj, frames, prefix="")
    (data / "holdout.txt").write_text("\n".join(held) + "\n")
    return {"image_dir": images, "mask_dir": masks, "poses": tj, "truth_mesh": None, "holdout": data / "holdout.txt",
            "until": "nerf"}


def prepare_dtu(folder: Path, data: Path) -> dict:
    """IDR / NeuS-layout DTU: its photos as they are, masks renamed after their photos (``mask/000.png``
    belongs to ``image/000000.png``), the cameras as transforms.json, every 8th photo held out."""
    import shutil

    from vision.cameras import write_transforms_json

    frames = load_dtu_neus(folder)
    masks = data / "masks"
    masks.mkdir(exist_ok=True)
    for i, fr in enumerate(frames):
        if not (masks / fr.name).exists():
            shutil.copyfile(folder / "mask" / f"{i:03d}.png", masks / fr.name)
    tj = data / "transforms.json"
    write_transforms_json(tj, frames, prefix="")
    (data / "holdout.txt").write_text("\n".join(fr.name for fr in frames[::8]) + "\n")
    return {"image_dir": folder / "image", "mask_dir": masks, "poses": tj, "truth_mesh": None,
            "holdout": data / "holdout.txt", "until": "nerf"}


# ---------------------------------------------------------------------------------------- figures


def depth_error(workspace: Path, truth_mesh: Path) -> dict | None:
    """Median |rendered median depth - true ray distance| over confident pixels, relative to the box
    diagonal, on the fused (training) views; None without a reference mesh."""
    from pipeline.evaluate import load_geometry, raycast_depth
    from vision.geometry import apply_transform

    v, f = load_geometry(truth_mesh)
    if f is None or not len(f):
        return None
    scene = json.loads((workspace / "rays" / "scene.json").read_text())
    v_norm = apply_transform(np.asarray(scene["norm_from_world"]), v)
    cams = {c["name"]: c for c in json.loads((workspace / "rays" / "cameras.json").read_text())}
    listing = json.loads((workspace / "depth" / "views.json").read_text())
    aabb = np.asarray(scene["aabb_norm"])
    diag = float(np.linalg.norm(aabb[1] - aabb[0]))
    errs = []
    for row in listing["views"][:8]:
        c = dict(cams[row["name"]], **{k: row[k] for k in ("K", "width", "height") if k in row})
        with np.load(workspace / "depth" / f"{row['name']}.npz") as z:
            pred, conf = z["ray_depth_median"], z["confidence"]
        true = raycast_depth(v_norm, f, np.asarray(c["K"]), np.asarray(c["c2w"]), c["height"], c["width"])
        ok = np.isfinite(true) & (conf > 0.5) & (pred > 0)
        errs.append(np.abs(pred[ok] - true[ok]))
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {"depth_error_median_rel": float(np.median(e) / diag) if len(e) else None, "pixels": int(len(e))}


def _stage_seconds(report: dict) -> dict:
    out = {}
    for name, s in report.get("stages", {}).items():
        out[name] = s.get("compute_seconds") if s.get("cached") else s.get("seconds")
    return out


ERROR_FIELDS = ("chamfer", "chamfer_rel_diagonal", "fscore", "precision", "recall", "threshold",
                "mesh_outside_crop_fraction")


def _error_fields(err: dict) -> dict:
    """The mesh-error figures a results row keeps (None where the run had no reference)."""
    return {k: err.get(k) for k in ERROR_FIELDS}


def object_psnr(workspace: Path, reference: Path) -> dict:
    """Held-out PSNR on the object alone: the pixels inside the reference cloud's outline in each held-out
    photo (pipeline.evaluate.reference_silhouette), from the nerf stage's render | photo pairs. One figure
    for fields trained with masks (composited on white) and without (the background learnt): the
    whole-photo PSNR of the one is set by the mask's edge, of the other by the background."""
    import json

    import cv2

    from pipeline.evaluate import load_geometry, reference_silhouette

    ref, _ = load_geometry(reference)
    cams = {c["name"]: c for c in json.loads((workspace / "rays" / "cameras.json").read_text())}
    valid = np.load(workspace / "rays" / "valid.npy", mmap_mode="r")
    sq, n = 0.0, 0
    for png in sorted((workspace / "nerf" / "holdout").glob("*.png")):
        c = next((c for name, c in cams.items() if name.rsplit(".", 1)[0] == png.stem or name == png.stem), None)
        pair = cv2.imread(str(png)).astype(np.float64) / 255.0
        if c is None or pair.shape[1] != 2 * c["width"]:
            continue
        H, W = c["height"], c["width"]
        # against the photo itself: with masks the pair's photo is composited on white outside them
        photo = cv2.imread(str(workspace / "rays" / "images" / (c["name"] + ".png"))).astype(np.float64) / 255.0
        sil = reference_silhouette(ref, np.asarray(c["K"]), np.asarray(c["c2w_world"]), H, W)
        sil &= np.asarray(valid[c["offset"]:c["offset"] + H * W]).reshape(H, W) > 0
        d = pair[:, :W][sil] - photo[sil]
        sq, n = sq + float((d * d).sum()), n + d.size
    return {"psnr_heldout_object_db": round(float(-10 * np.log10(sq / n)), 3)} if n else {}


def _summarise(report: dict, workspace: Path, prep: dict, job: dict) -> dict:
    nerf, mesh = report.get("nerf", {}), report.get("mesh", {})
    err = mesh.get("error", {}) if isinstance(mesh, dict) else {}
    stage_s = _stage_seconds(report)
    row = {
        "stage_seconds": stage_s,
        "seconds_total": round(sum(v for v in stage_s.values() if v), 2),
        "seconds_to_mesh_after_rays": round(sum(stage_s.get(k) or 0 for k in ("mvs", "nerf", "depth", "fuse", "mesh")), 2),
        "peak_rss_mb": max([s.get("peak_rss_mb") or 0 for s in report.get("stages", {}).values()] or [0]),
        "psnr_heldout_db": nerf.get("holdout_psnr_db"), "ssim_heldout": nerf.get("holdout_ssim"),
        "psnr_train_db": nerf.get("train_psnr_db"), "nerf_model": nerf.get("model"),
        "depth_source": report.get("depth", {}).get("source"),
        "depth_refine_search": report.get("depth", {}).get("refine_search"),
        "box_source": report.get("rays", {}).get("box_source"),
        "mesh_unseen_fraction": err.get("mesh_unseen_fraction"), "chamfer_rel_diagonal_all": err.get("chamfer_rel_diagonal_all"),
        "nerf_steps": nerf.get("steps"), "nerf_params": nerf.get("params"), "nerf_param_mb": nerf.get("param_mb"),
        "nerf_train_seconds": nerf.get("train_seconds"), "nerf_stopped_by": nerf.get("stopped_by"),
        "samples_per_ray": nerf.get("samples_per_ray"),
        **_error_fields(err), "watertight": mesh.get("watertight"), "faces": mesh.get("faces"),
        "units": mesh.get("units"), "scale_source": mesh.get("scale_source"),
    }
    pe = report.get("sfm", {}).get("pose_error", {})
    if job["method"] == "ours-sfm" and pe:
        row["pose_rotation_error_deg_median"] = pe.get("rotation_error_deg_median")
        row["pose_centre_error_rel_median"] = pe.get("center_error_rel_median")
    if prep.get("truth_mesh") and job["scene"] in SUITE_SCENES and (workspace / "nerf" / "holdout").is_dir():
        try:
            row.update(object_psnr(workspace, prep["truth_mesh"]))
        except Exception as e:
            row["object_psnr_note"] = f"{type(e).__name__}: {e}"
    if prep.get("truth_mesh") and (workspace / "depth" / "views.json").exists():
        try:
            row.update(depth_error(workspace, prep["truth_mesh"]) or {})
        except Exception as e:  # a figure that cannot be computed is reported, not fatal
            row["depth_error_note"] = f"{type(e).__name__}: {e}"
    return row


# ------------------------------------------------------------------------------------------- jobs


def job_config(scene: Scene, job: dict, extra: list[str]):
    from pipeline.config import load_config

    sets = list(scene.overrides) + list(extra)
    if job["budget_s"]:
        # quality at a given training time: every phase fitted into the budget (not the product's
        # step schedule, whose result does not depend on the machine's speed)
        sets += [f"nerf.time_budget_s={job['budget_s']}", "nerf.max_steps=1000000", "nerf.schedule=time"]
    return load_config(job["preset"], overrides=sets), sets


def _share_sfm(scene_dir: Path, ws: Path) -> None:
    """A new workspace starts from another method's sfm folder of the same scene: the same photos, poses
    and sfm config make the same cache key, so the runner takes it as cached (a different key recomputes)."""
    if (ws / "sfm").exists() or not scene_dir.is_dir():
        return
    for other in sorted(scene_dir.iterdir()):
        if other != ws and (other / "sfm" / "manifest.json").exists():
            ws.mkdir(parents=True, exist_ok=True)
            shutil.copytree(other / "sfm", ws / "sfm")
            return


def run_pipeline_job(scene: Scene, prep: dict, job: dict) -> dict:
    from pipeline.runner import RunInputs, reconstruct

    method = job["method"]
    if scene.name in SUITE_SCENES:
        extra = SUITE_METHODS[method]
    else:
        extra = METHODS[method]
    cfg, sets = job_config(scene, job, extra)
    ws = WORK / scene.name / f"{method}-{job['preset']}"
    _share_sfm(WORK / scene.name, ws)
    posed = method != "ours-sfm"
    run = RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"], poses=prep["poses"] if posed else None,
                    truth=prep["poses"], truth_mesh=prep["truth_mesh"], holdout=prep.get("holdout"))
    until = "nerf" if method == "vanilla" else prep.get("until")  # see VANILLA_NOTE
    report = reconstruct(run, ws, cfg, until=until, log=lambda s: None)
    row = _summarise(report, ws, prep, job)
    row["overrides"] = sets
    if method == "vanilla":
        row["note"] = VANILLA_NOTE
        row["seconds_to_mesh_after_rays"] = None
        row["eval_seconds"] = report["nerf"].get("eval_seconds")
    return row


VANILLA_NOTE = ("vanilla runs nerf only: rendering its depth for every training view (~1M rays x 192 MLP "
                "samples) takes longer on 2 CPU cores than the whole budget sweep, so it has no mesh row")


def run_sgbm_job(scene: Scene, prep: dict, job: dict) -> dict:
    """Shares sfm + rays with the `ours` workspace (same keys), then stereo depth → fuse → mesh."""
    from pipeline.evaluate import mesh_error_against_truth
    from pipeline.runner import RunInputs, StageContext, reconstruct
    from stages import fuse as fuse_stage
    from stages import mesh as mesh_stage
    from stages.rays.split import holdout_split

    from bench.classical import stereo_depth_maps

    # on the suite at the field's 320x256 (its rows fail at any size: see the suite's note)
    cfg, sets = job_config(scene, job, ["rays.downscale=4"] if scene.name in SUITE_SCENES else [])
    ws = WORK / scene.name / "sgbm"
    _share_sfm(WORK / scene.name, ws)
    run = RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"], poses=prep["poses"],
                    truth=prep["poses"], truth_mesh=prep["truth_mesh"])
    report = reconstruct(run, ws, cfg, until="rays", log=lambda s: None)
    stage_s = _stage_seconds(report)
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    train, _ = holdout_split([c["name"] for c in cams], cfg.rays.holdout_every, None)
    def once():
        timings = {}
        for name in ("depth", "fuse", "mesh"):
            shutil.rmtree(ws / name, ignore_errors=True)
        t = time.perf_counter()
        info = stereo_depth_maps(ws / "rays", ws / "depth", train, log=lambda s: None)
        timings["depth"] = time.perf_counter() - t
        for name, mod, section in (("fuse", fuse_stage, cfg.fuse), ("mesh", mesh_stage, cfg.mesh)):
            out = ws / name
            out.mkdir()
            ctx = StageContext(name=name, config=section, inputs={r: ws / r for r in mod.REQUIRES}, out_dir=out,
                               run=run, device="cpu", log=lambda s: None, workspace=ws, resume_dir=ws / ".resume")
            t = time.perf_counter()
            figures = mod.run(ctx)
            timings[name] = time.perf_counter() - t
        return timings, info, figures

    # cheap enough to repeat: the median of three runs (the result itself is deterministic)
    runs = [once()]
    if sum(runs[0][0].values()) < 60:
        runs += [once(), once()]
    timings = {k: float(np.median([r[0][k] for r in runs])) for k in runs[0][0]}
    info, mesh_fig = runs[-1][1], runs[-1][2]
    stage_s.update({k: round(v, 3) for k, v in timings.items()})
    err = mesh_error_against_truth(ws, prep["truth_mesh"], prep["poses"], cfg.mesh.evaluation_threshold,
                                   cfg.mesh.evaluation_crop_margin) \
        if prep["truth_mesh"] else {}
    return {"stage_seconds": stage_s, "seconds_total": round(sum(v for v in stage_s.values() if v), 2),
            "seconds_to_mesh_after_rays": round(sum(timings.values()), 2),
            "peak_rss_mb": None, "psnr_heldout_db": None, "stereo_valid_fraction": round(info["valid_fraction"], 4),
            "repeats": len(runs),
            **_error_fields(err), "watertight": mesh_fig.get("watertight"),
            "faces": mesh_fig.get("faces"), "units": mesh_fig.get("units"), "overrides": sets}


def run_job_isolated(job: dict, timeout_s: float = 7200) -> dict:
    """One job in a fresh Python process: its peak memory is its own, a crash or a leak stays there."""
    p = subprocess.run([sys.executable, "-m", "bench.run", "--job", json.dumps(job)], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout_s)
    lines = [ln for ln in p.stdout.strip().splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = " | ".join((p.stderr or p.stdout).strip().splitlines()[-6:])
        raise RuntimeError(f"job exited {p.returncode}: {tail[-1500:]}")
    return json.loads(lines[-1])


def speed_probe() -> float:
    """Seconds for a fixed torch workload (volume-rendering weights forward and backward), taken just
    before each job: this machine's speed drifts between runs (the same 60 s job did 2204 steps at
    14:45 and 1112 at 16:35 on one day), so rows whose probes differ were not measured on equal terms."""
    import torch

    from stages.nerf.render import render_weights

    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(4096, 128, generator=g).requires_grad_(True)
    delta = torch.full((4096, 128), 0.01)
    render_weights(sigma, delta)[0].sum().backward()  # first-call costs stay out of the figure
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(10):
            render_weights(sigma, delta)[0].sum().backward()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def run_job(job: dict) -> dict:
    scene = SCENES[job["scene"]]
    prep = prepare_scene(scene)
    probe = speed_probe()
    t0 = time.perf_counter()
    if job["method"] == "sgbm":
        row = run_sgbm_job(scene, prep, job)
    elif job["method"] == "nerfacto":
        from bench.nerfstudio_peer import run_nerfacto_job

        row = run_nerfacto_job(scene, prep, job, WORK)
    else:
        row = run_pipeline_job(scene, prep, job)
    row["wall_seconds"] = round(time.perf_counter() - t0, 2)
    row["speed_probe_s"] = round(probe, 4)
    row["finished_at"] = time.strftime("%Y-%m-%d %H:%M")
    return row


# ------------------------------------------------------------------------------------------ machine


def machine() -> dict:
    import torch

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "memory_gb": mem_gb, "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "device": "cuda" if torch.cuda.is_available() else "cpu", "os": platform.platform()}


def warmup() -> dict:
    """First-call costs, measured apart so no job pays them: imports, torch's first kernels, open3d."""
    t = time.perf_counter()
    import open3d  # noqa: F401
    import pycolmap  # noqa: F401
    import pymeshlab  # noqa: F401
    import torch

    t_import = time.perf_counter() - t
    t = time.perf_counter()
    from stages.nerf.render import render_weights  # noqa: F401

    x = torch.randn(4096, 64, requires_grad=True)
    (torch.nn.functional.softplus(x).cumsum(-1).sum()).backward()
    return {"imports_s": round(t_import, 2), "first_kernels_s": round(time.perf_counter() - t, 3)}


def load_results(path: Path = RESULTS) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    return {"runs": []}


def save_results(res: dict, path: Path = RESULTS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=1, default=str))
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--list", default="standard", choices=sorted(LISTS))
    ap.add_argument("--only", nargs="*", help="run only these scenes (robovision-suite: its eight captures)")
    ap.add_argument("--methods", nargs="*", help="run only these methods (e.g. abl-none abl-tv abl-distortion)")
    ap.add_argument("--fresh", action="store_true", help="drop earlier results and workspaces first")
    ap.add_argument("--report-only", action="store_true", help="rewrite BENCHMARKS.md from results.json")
    ap.add_argument("--job", help=argparse.SUPPRESS)  # internal: run one job (JSON) and print its row
    args = ap.parse_args(argv)
    if args.job:
        print(json.dumps(run_job(json.loads(args.job)), default=str))
        return 0
    from bench.report import write_benchmarks

    results_path, page = outputs(args.list)
    if args.report_only:
        write_benchmarks(load_results(results_path), page)
        return 0
    only = [n for o in (args.only or []) for n in (SUITE_SCENES if o == "robovision-suite" else [o])]
    jobs = [j for j in LISTS[args.list] if (not only or j["scene"] in only)
            and (not args.methods or j["method"] in args.methods)]
    if args.fresh:
        # only this list's results and its scenes' workspaces: the other list's figures stay
        for name in sorted({j["scene"] for j in jobs}):
            shutil.rmtree(WORK / name, ignore_errors=True)
        results_path.unlink(missing_ok=True)
    WORK.mkdir(parents=True, exist_ok=True)
    res = load_results(results_path)
    res.update({"machine": machine(), "warmup": warmup(), "list": args.list,
                "command": f"make bench{'-quick' if args.list == 'quick' else ''}",
                "started": time.strftime("%Y-%m-%d %H:%M:%S")})
    key = lambda j: (j["scene"], j["method"], j["preset"], j["budget_s"])  # noqa: E731
    done = {key(r) for r in res["runs"] if r.get("list") == args.list and r.get("status") == "ok"}  # failed: retried
    try:
        from tqdm import tqdm

        bar = tqdm(jobs, desc="bench", unit="job")
        for job in bar:
            if key(job) in done:
                continue
            bar.set_postfix_str(f"{job['scene']} {job['method']} {job['preset']} {job['budget_s']} s")
            try:
                row = run_job_isolated(job)
                row["status"] = "ok"
            except KeyboardInterrupt:
                raise
            except Exception as e:  # one failed baseline must not stop the others; the error is recorded
                row = {"status": "failed", "error": f"{type(e).__name__}: {e}"}
                print(f"\n[bench] {key(job)} failed: {row['error']}", file=sys.stderr)
            row.update(job, list=args.list)
            res["runs"] = [r for r in res["runs"] if not (key(r) == key(job) and r.get("list") == args.list)]
            res["runs"].append(row)
            save_results(res, results_path)
    finally:
        res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
        save_results(res, results_path)
        write_benchmarks(res, page)
    return 0


if __name__ == "__main__":
    sys.exit(main())
