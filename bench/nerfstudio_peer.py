"""The peer baseline: nerfstudio's nerfacto on the CPU, in its own venv (bench/.venv-ns, made by
bench/setup_nerfstudio.sh), on exactly the views, cameras and held-out split our pipeline uses.

nerfstudio has no time budget, so the iteration count is the budget over its measured seconds per
step on this machine (calibrated once per scene with a short run). Its held-out renders come from
`ns-eval --render-output-path`; PSNR/SSIM are computed by our own vision.image_metrics against our copy of
the held-out photos, not taken from nerfstudio's output."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NS_VENV = ROOT / "bench" / ".venv-ns"
SETUP_NOTE = ("nerfstudio 1.1.5 in bench/.venv-ns (bench/setup_nerfstudio.sh); the one change: torchmetrics' LPIPS "
              "class, which downloads AlexNet weights when nerfacto is built, is replaced by a no-op through a "
              "sitecustomize.py in that venv (no network here). Flags: --machine.device-type cpu "
              "--pipeline.model.implementation torch --vis tensorboard, nerfstudio-data --eval-mode filename.")


class PeerUnavailable(RuntimeError):
    pass


def ns_data_from_rays(rays_dir: Path, out: Path, held_out: set[str]) -> dict:
    """A nerfstudio data folder: our undistorted views (train_/eval_ prefixes give the split) and a
    transforms.json with OpenGL camera-to-world matrices in our normalised frame."""
    from vision.geometry import c2w_cv_to_gl

    out.mkdir(parents=True, exist_ok=True)
    (out / "images").mkdir(exist_ok=True)
    frames, names = [], {}
    for c in json.loads((rays_dir / "cameras.json").read_text()):
        tag = "eval" if c["name"] in held_out else "train"
        fname = f"{tag}_{Path(c['name']).stem}.png"
        shutil.copyfile(rays_dir / "images" / (c["name"] + ".png"), out / "images" / fname)
        K = np.asarray(c["K"])
        frames.append({"file_path": f"images/{fname}", "fl_x": K[0, 0], "fl_y": K[1, 1],
                       # nerfstudio's rays go through pixel index + 0.5, like ours: cx unchanged
                       "cx": K[0, 2], "cy": K[1, 2], "w": c["width"], "h": c["height"],
                       "transform_matrix": c2w_cv_to_gl(np.asarray(c["c2w"])).tolist()})
        names[fname] = c["name"]
    (out / "transforms.json").write_text(json.dumps({"camera_model": "PINHOLE", "frames": frames}, indent=1))
    return names


def _ns(cmd: list[str], log: Path, timeout: float) -> float:
    t = time.perf_counter()
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        p = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=timeout,
                           env={"PATH": f"{NS_VENV / 'bin'}:/usr/bin:/bin", "HOME": str(log.parent),
                                "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore"})
    if p.returncode != 0:
        tail = log.read_text().strip().splitlines()[-8:]
        raise RuntimeError(f"{cmd[0]} exited {p.returncode}: " + " | ".join(tail)[-800:])
    return time.perf_counter() - t


def train(data: Path, out: Path, iterations: int, log: Path, timeout: float = 3600) -> tuple[float, Path]:
    cmd = [str(NS_VENV / "bin" / "ns-train"), "nerfacto", "--output-dir", str(out), "--experiment-name", "bench",
           "--timestamp", "run", "--max-num-iterations", str(iterations), "--steps-per-save", str(iterations),
           "--steps-per-eval-batch", "1000000", "--steps-per-eval-image", "1000000",
           "--steps-per-eval-all-images", "1000000", "--machine.device-type", "cpu",
           "--pipeline.model.implementation", "torch", "--vis", "tensorboard",
           "--logging.local-writer.enable", "False",
           "nerfstudio-data", "--data", str(data), "--eval-mode", "filename"]
    seconds = _ns(cmd, log, timeout)
    config = out / "bench" / "nerfacto" / "run" / "config.yml"
    return seconds, config


def run_nerfacto_job(scene, prep: dict, job: dict, work: Path) -> dict:
    import cv2
    import torch

    from pipeline.config import load_config
    from vision.image_metrics import psnr, ssim
    from pipeline.runner import RunInputs, reconstruct
    from stages.rays.split import holdout_split

    if not (NS_VENV / ".installed").exists():
        raise PeerUnavailable(f"{NS_VENV} is not set up: run `bash bench/setup_nerfstudio.sh` (needs pip access "
                              "to nerfstudio==1.1.5 and its ~250 dependencies)")
    cfg = load_config(job["preset"], overrides=list(scene.overrides))
    ws = work / scene.name / "nerfacto"
    run = RunInputs(image_dir=prep["image_dir"], mask_dir=prep["mask_dir"], poses=prep["poses"])
    reconstruct(run, ws, cfg, until="rays", log=lambda s: None)
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    _, held = holdout_split([c["name"] for c in cams], cfg.rays.holdout_every, None)
    data = ws / "ns-data"
    shutil.rmtree(data, ignore_errors=True)
    names = ns_data_from_rays(ws / "rays", data, set(held))
    log = ws / "ns.log"
    calib = ws / "calibration.json"
    if not calib.exists():
        # seconds per step from the difference of two short runs, so start-up is not counted
        t_a, _ = train(data, ws / "ns-cal-a", 2, log)
        t_b, _ = train(data, ws / "ns-cal-b", 8, log)
        calib.write_text(json.dumps({"startup_s": t_a - 2 * (t_b - t_a) / 6, "s_per_step": (t_b - t_a) / 6}))
    c = json.loads(calib.read_text())
    iterations = max(1, int(round(job["budget_s"] / max(c["s_per_step"], 1e-3))))
    out = ws / f"ns-train-{job['budget_s']}"
    shutil.rmtree(out, ignore_errors=True)
    wall, config = train(data, out, iterations, log)
    renders = ws / f"ns-renders-{job['budget_s']}"
    shutil.rmtree(renders, ignore_errors=True)
    t = time.perf_counter()
    _ns([str(NS_VENV / "bin" / "ns-eval"), "--load-config", str(config), "--output-path", str(ws / "ns-eval.json"),
         "--render-output-path", str(renders)], log, 3600)
    render_s = time.perf_counter() - t
    # the saved "img" is [ground truth | prediction] side by side; match it to our held-out photo by its
    # ground-truth half, then score the prediction half against our own copy of the photo
    ours = {n: cv2.imread(str(ws / "rays" / "images" / (n + ".png")))[..., ::-1].astype(np.float32) / 255 for n in held}
    p_list, s_list = [], []
    for f in sorted(renders.glob("*_img_*.png")):
        both = cv2.imread(str(f))[..., ::-1].astype(np.float32) / 255
        W = both.shape[1] // 2
        gt_half, pred = both[:, :W], both[:, W:]
        name = min(ours, key=lambda n: float(np.mean((ours[n] - gt_half) ** 2)) if ours[n].shape == gt_half.shape
                   else np.inf)
        a = torch.from_numpy(pred)
        b = torch.from_numpy(ours[name])
        p_list.append(psnr(a, b))
        s_list.append(ssim(a, b))
    if not p_list:
        raise RuntimeError(f"ns-eval wrote no renders into {renders}")
    return {"stage_seconds": {"nerf": round(wall, 2)}, "nerf_train_seconds": round(iterations * c["s_per_step"], 2),
            "ns_train_wall_seconds": round(wall, 2), "ns_startup_seconds": round(c["startup_s"], 2),
            "ns_seconds_per_step": round(c["s_per_step"], 3), "nerf_steps": iterations,
            "render_seconds": round(render_s, 2), "psnr_heldout_db": float(np.mean(p_list)),
            "ssim_heldout": float(np.mean(s_list)), "holdout_views_evaluated": len(p_list),
            "seconds_to_mesh_after_rays": None, "note": SETUP_NOTE + " No mesh: ns-export's TSDF/Poisson exporters "
            "were not run (they need CUDA-side rendering of every view; the peer row is PSNR only)."}
