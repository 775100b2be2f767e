"""The training loop: steps, schedules, the convergence test, checkpoints that survive an interrupt.

Progress is step / max_steps: every schedule (learning-rate decay, coarse-to-fine, colour capacity,
the convergence check) runs on steps, never on seconds, so the same rays and config give the same field
on a quiet or a busy machine (bit-for-bit on the CPU). The time budget only caps: a run it cuts short
says so (``stopped_by`` 'time budget', ``converged`` false) and is the one result that depends on speed.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from .capacity import Visibility, choose_resolution, view_dependence
from .data import TrainingError, Views
from .field import GridField, OutsideGrid, SDFGridField, render_grid
from .model import (
    DENSITY_RAW_BOUNDS,
    build_model,
    pixel_mean,
    pixel_rays,
    render_rays,
    subpixel_offsets,
)
from .vanilla import VanillaNeRF


class _DeferredInterrupt:
    """Holds Ctrl-C / SIGTERM until the training loop reaches a step boundary.

    An interrupt raised in the middle of a step (random batch drawn, half the parameters updated)
    would leave a checkpoint that does not resume to the uninterrupted result. A second signal while
    one is pending interrupts at once, for a user who really means it."""

    def __init__(self):
        import signal
        import threading

        self.requested = None
        self.forced = False
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.getsignal(sig)
                signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.requested is not None:
            self.forced = True
            raise KeyboardInterrupt(f"signal {signum} (second)")
        self.requested = signum

    def check(self):
        if self.requested is not None:
            raise KeyboardInterrupt(f"signal {self.requested}")

    def restore(self):
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def save_checkpoint(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device) -> dict | None:
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception:  # a torn or foreign file: start over rather than trust it
        return None


def rows_read(p: torch.Tensor, reads: list) -> torch.Tensor:
    """The row indices of grid ``p`` that a step's reads recorded (row masks or corner-index tensors)."""
    mark = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
    for r in reads:
        if r.dtype == torch.bool:
            mark |= r
        else:
            mark[r.reshape(-1)] = True
    return mark.nonzero().squeeze(1)


class Trainer:
    def __init__(self, cfg, train: Views, held: Views, cams_train: list, aabb: np.ndarray, has_masks: bool,
                 device, log, masks_train=None, checkpoint: Path | None = None, depth_prior=None):
        self.cfg, self.train, self.held, self.device, self.log = cfg, train, held, device, log
        self.has_masks = has_masks
        self.checkpoint = checkpoint
        self.decisions: list[str] = []
        self.curve: list[dict] = []
        self.events: dict = {"nonfinite_steps": 0, "lr_drops": 0}
        self.eikonal_term = 0.0
        """The signed-distance grid's last eikonal term (the report's sdf_eikonal_term)."""
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.bg_raw = torch.zeros(3, device=device, requires_grad=not has_masks)
        use_env = cfg.model == "grid" and not has_masks and cfg.background == "envmap"
        use_outside = cfg.model == "grid" and not has_masks and cfg.background in ("grid", "auto")
        env_res = tuple(cfg.env_resolution) if use_env else None
        if use_env or use_outside:
            self.bg_raw.requires_grad_(False)
        self.depth_prior = None
        if depth_prior is not None and cfg.depth_weight > 0 and len(depth_prior[0]):
            self.depth_prior = tuple(p.to(device) for p in depth_prior)
        seed_rays = depth_prior if depth_prior is not None and cfg.seed_from_depths and len(depth_prior[0]) else None
        aabb_t = torch.tensor(aabb, dtype=torch.float32, device=device)
        if cfg.model == "vanilla":
            self.model = VanillaNeRF(aabb_t, cfg.vanilla_coarse_samples, cfg.vanilla_fine_samples,
                                     cfg.vanilla_width).to(device)
            self.levels = []
            self.decide(f"vanilla NeRF: 2 x 8x{cfg.vanilla_width} MLPs, {cfg.vanilla_coarse_samples} coarse + "
                        f"{cfg.vanilla_fine_samples} fine samples per ray")
        else:
            res, why = choose_resolution(cfg, cams_train, aabb)
            self.capacity = why
            self.final_res = res
            n_levels = max(1, cfg.coarse_to_fine_levels)
            self.levels = [tuple(max(4, int(round((r - 1) / 2 ** (n_levels - 1 - i))) + 1) for r in res)
                           for i in range(n_levels)]
            self.decide(f"grid resolution {res[0]}x{res[1]}x{res[2]} from {why['resolution_limited_by']} "
                        f"(pixel footprint {why['pixel_footprint']:.4f}, voxel {why['voxel_size_target']:.4f} "
                        f"normalised units); coarse-to-fine levels {[list(l) for l in self.levels]}")
            if cfg.geometry == "sdf":
                self.model = SDFGridField(aabb_t, self.levels[0], 0, cfg.alpha_init, cfg.step_voxels, env_res,
                                          cfg.sdf_beta_voxels).to(device)
                self.decide(f"geometry: a signed distance on the grid (VolSDF density, beta {cfg.sdf_beta_voxels:g} "
                            f"voxels to start, eikonal weight {cfg.sdf_eikonal_weight:g})")
            else:
                self.model = GridField(aabb_t, self.levels[0], 0, cfg.alpha_init, cfg.step_voxels, env_res).to(device)
            if use_outside:
                self.model.outside = OutsideGrid(aabb_t, cfg.outside_resolution, cfg.outside_samples,
                                                 cfg.alpha_init).to(device)
                self.decide(f"background: a {cfg.outside_resolution}^3 grid over the contracted surroundings of the "
                            f"box, {cfg.outside_samples} samples a ray behind it (no masks: the photos show more than "
                            "the object)")
            if env_res:
                self.decide(f"background: an environment map of {env_res[0]}x{env_res[1]} directions (no masks: the "
                            "photos show more than the object)")
            if self.depth_prior is not None:
                self.decide(f"depth supervision: {len(self.depth_prior[0])} rays with a photo-consistent depth, weight "
                            f"{cfg.depth_weight:g}, {cfg.depth_rays} a step")
            if seed_rays is not None:
                from .seed import seed_density

                di, dt = seed_rays[0].to(device), seed_rays[1].to(device)
                counts = seed_density(self.model, train.origins[di], train.directions[di], dt)
                self.decide(f"density seeded from {len(di)} depths: {counts['opaque_vertices']} vertices opaque, "
                            f"{counts['clear_vertices']} cleared in front of them, of {counts['vertices']}")
            self.visibility = Visibility(cams_train, masks_train, device)
            self.refresh_seen()
        self.step = 0
        self.seconds = 0.0
        self.level = 0
        self.sh_checks_done = 0
        self.lr_scale = 1.0
        self.best = (-math.inf, 0)
        self.stopped_by = None
        self.stop_reason = None
        self.make_optimizer()
        val = torch.Generator().manual_seed(cfg.seed + 1)
        pool = held.valid_idx.cpu() if held.valid_idx is not None else None
        n_pool = len(held) if pool is None else len(pool)
        n_val = min(cfg.eval_rays, n_pool)
        pick = torch.randperm(n_pool, generator=val)[:n_val]
        self.val_idx = (pick if pool is None else pool[pick].long()).to(device) if n_val else None

    def decide(self, text: str) -> None:
        self.decisions.append(text)
        self.log(f"[nerf] {text}")

    # -------------------------------------------------------------- capacity schedule
    def refresh_seen(self):
        self.seen, info = self.visibility.cells(self.model)
        self.model.occupancy = self.seen.clone()
        self.seen_info = info

    @torch.no_grad()
    def update_occupancy(self):
        self.model.occupancy = self.seen & self.model.cells_above(self.cfg.occupancy_alpha)

    @torch.no_grad()
    def occupied_box(self, margin_cells: int = 2):
        occ = self.model.occupancy
        if not bool(occ.any()):
            return None
        idx = occ.nonzero()
        lo, hi = idx.min(0).values - margin_cells, idx.max(0).values + 1 + margin_cells
        cells = torch.tensor(occ.shape, device=idx.device)
        lo, hi = lo.clamp_min(0), torch.minimum(hi, cells)
        a = self.model.aabb
        size = (a[1] - a[0]) / cells
        return torch.stack([a[0] + lo * size, a[0] + hi * size])

    def maybe_grow(self, progress: float):
        cfg = self.cfg
        if not isinstance(self.model, GridField):
            return
        while self.level + 1 < len(self.levels) and progress >= cfg.upsample_at[self.level]:
            self.level += 1
            old_box = self.model.aabb.clone()
            box = self.occupied_box()
            target = self.levels[self.level]
            if box is not None and cfg.shrink_box:
                # keep the voxel size of the target level over the shrunk box
                ext0 = (old_box[1] - old_box[0])
                frac = ((box[1] - box[0]) / ext0).clamp(max=1.0)
                target = tuple(max(4, int(math.ceil((t - 1) * float(f))) + 1) for t, f in zip(target, frac))
            else:
                box = old_box
            self.model.resample(box, target)
            self.refresh_seen()
            self.update_occupancy()
            self.make_optimizer()
            vol = float(torch.prod(box[1] - box[0]) / torch.prod(old_box[1] - old_box[0]))
            self.decide(f"step {self.step}: grid {list(target)} over the occupied box ({100 * vol:.0f} % of the "
                        f"previous box volume), {self.model.params() / 1e6:.2f} M parameters")

    def maybe_raise_sh(self, progress: float):
        cfg = self.cfg
        if not isinstance(self.model, GridField) or self.sh_checks_done >= len(cfg.sh_check_at):
            return
        if progress < cfg.sh_check_at[self.sh_checks_done] or self.model.sh_degree >= cfg.sh_degree_max:
            return
        self.sh_checks_done += 1
        idx = self.train.sample(cfg.sh_probe_rays, self.gen)
        vd = view_dependence(self.model, self.train, idx, self.background())
        raise_it = vd["share"] >= cfg.sh_min_share
        verdict = f"raise SH degree to {self.model.sh_degree + 1}" if raise_it else f"keep SH degree {self.model.sh_degree}"
        self.decide(f"step {self.step}: view-dependent share of the colour residual {100 * vd['share']:.1f} % "
                    f"(threshold {100 * cfg.sh_min_share:.0f} %, residual MSE {vd['residual_mse']:.2e}): {verdict}")
        if raise_it:
            self.model.raise_sh_degree(self.model.sh_degree + 1)
            self.make_optimizer()

    def background(self):
        return torch.ones(3, device=self.device) if self.has_masks else torch.sigmoid(self.bg_raw)

    def make_optimizer(self):
        cfg = self.cfg
        self.aux_opt = None
        if isinstance(self.model, GridField):
            from .grid import RowAdam

            # a finite but exploding density must not become inf in the next step: clamped where it moves
            self.opt = RowAdam([self.model.density, self.model.colour], [cfg.lr_density, cfg.lr_colour],
                               bounds=[DENSITY_RAW_BOUNDS, None])
            aux = [{"params": [self.bg_raw], "lr": 1e-2}] if self.bg_raw.requires_grad else []
            if isinstance(self.model, SDFGridField):
                aux.append({"params": [self.model.log_beta], "lr": 1e-2})
            if self.model.env is not None:
                aux.append({"params": [self.model.env], "lr": cfg.env_lr})
            if self.model.outside is not None:
                aux.append({"params": list(self.model.outside.parameters()), "lr": cfg.outside_lr})
            if aux:
                self.aux_opt = torch.optim.Adam(aux)
        else:
            params = list(self.model.parameters()) + ([self.bg_raw] if self.bg_raw.requires_grad else [])
            self.opt = torch.optim.Adam(params, lr=cfg.vanilla_lr)

    def set_lr(self, progress: float):
        scale = self.lr_scale * self.cfg.lr_decay ** min(progress, 1.0)
        if isinstance(self.model, GridField):
            self.opt.lrs = [b * scale for b in self.opt.base_lrs]
        else:
            for g in self.opt.param_groups:
                g["lr"] = self.cfg.vanilla_lr * scale

    # -------------------------------------------------------------- steps
    def progress(self) -> float:
        by_steps = self.step / max(self.cfg.max_steps, 1)
        if self.cfg.schedule == "time":
            return max(by_steps, self.seconds / max(self.cfg.time_budget_s, 1e-9))
        return by_steps

    def train_step(self):
        cfg = self.cfg
        batch = cfg.batch_rays if isinstance(self.model, GridField) else cfg.vanilla_batch_rays
        S = cfg.pixel_samples
        # S rays a pixel: as many rays a step, 1/S the pixels
        idx = self.train.sample(max(1, batch // S), self.gen)
        tr = self.train
        offsets = subpixel_offsets(len(idx), S, self.gen) if S > 1 else None
        jitter = torch.rand(len(idx) * S, generator=self.gen).to(self.device)
        self.touched = ([], [])
        if isinstance(self.model, GridField):
            self.model.touched = self.touched
        grid = isinstance(self.model, GridField)
        distortion = grid and cfg.distortion_weight > 0
        out = render_rays(self.model, *pixel_rays(tr, idx, offsets),
                          self.background(), generator=self.gen, jitter=jitter, want_distortion=distortion)
        if S > 1:
            out = dict(out, **{k: pixel_mean(out[k], S) for k in ("rgb", "opacity", "rgb_coarse") if k in out})
        target = tr.rgb[idx]
        mse = torch.mean((out["rgb"] - target) ** 2)
        loss = mse
        if grid and self.depth_prior is not None:
            rays, t_star, w_star = self.depth_prior
            pick = torch.randint(0, len(rays), (cfg.depth_rays,), generator=self.gen).to(self.device)
            di, dt, dw = rays[pick], t_star[pick], w_star[pick]
            dout = render_grid(self.model, tr.origins[di], tr.directions[di], tr.near_far[di, 0], tr.near_far[di, 1],
                               self.background(), jitter=torch.rand(len(di), generator=self.gen).to(self.device),
                               depth_target=dt, depth_sigma=cfg.depth_sigma_voxels * self.model.voxel_size)
            loss = loss + cfg.depth_weight * (dw * dout["depth_loss"]).mean() + torch.mean((dout["rgb"] - tr.rgb[di]) ** 2)
        if "rgb_coarse" in out:
            loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
        if self.has_masks and cfg.opacity_weight > 0:
            loss = loss + cfg.opacity_weight * torch.mean((out["opacity"] - tr.mask[idx]) ** 2)
        if distortion:
            loss = loss + cfg.distortion_weight * out["distortion"].mean()
        self.opt.zero_grad()
        if self.aux_opt is not None:
            self.aux_opt.zero_grad()
        ok = bool(torch.isfinite(loss))
        if ok:
            loss.backward()
            if grid:
                self.add_total_variation()
                self.add_eikonal()
                ok = self.opt.step(list(self.touched))
            else:
                ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.model.parameters())
                if ok:
                    self.opt.step()
            if ok and self.aux_opt is not None:
                self.aux_opt.step()
        if grid:
            self.model.touched = None
        if not ok:
            self.events["nonfinite_steps"] += 1
            self.events["lr_drops"] += 1
            self.lr_scale *= 0.5
            self.opt.zero_grad()
            self.log(f"[nerf] step {self.step}: non-finite loss or gradient; step skipped, learning rate "
                     f"lowered to {self.lr_scale:g} x")
            if self.events["nonfinite_steps"] > self.cfg.max_nonfinite_steps:
                raise TrainingError(f"training diverged: {self.events['nonfinite_steps']} non-finite steps; "
                                    "lower nerf.lr_density / nerf.lr_colour (or nerf.vanilla_lr)")
            return None
        return float(mse.detach()), out["samples"] / (len(idx) * S)

    @torch.no_grad()
    def add_total_variation(self):
        """nerf.tv_density / tv_colour: a smoothing pull on the grid rows this step's render read
        (grid.tv_gradient_rows), added to their gradient before the optimiser step."""
        from .grid import fused_ops, tv_gradient_rows

        if self.progress() > self.cfg.tv_until:
            return
        m = self.model
        for p, weight, reads in ((m.density, self.cfg.tv_density, self.touched[0]),
                                 (m.colour, self.cfg.tv_colour, self.touched[1])):
            if weight <= 0 or not reads:
                continue
            k = fused_ops(p)
            if k is not None and getattr(p, "row_grad", None) is not None:
                # the render kernel's own row mask is the answer (touched_rows would scan its gradient too)
                one = len(reads) == 1 and reads[0].dtype == torch.bool and reads[0].numel() == p.shape[0]
                mark = reads[0] if one else k.touched_rows(p.row_grad, list(reads))[0]
                k.tv_add_rows(p.detach(), p.row_grad, mark, list(m.res), float(weight))
                continue
            rows = rows_read(p, reads)
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            p.grad[rows] += tv_gradient_rows(p.detach(), m.res, rows, float(weight))

    @torch.no_grad()
    def add_eikonal(self):
        """nerf.sdf_eikonal_weight: the eikonal pull on the distance grid's rows this step read
        (SDFGridField.eikonal_rows), added to their gradient as the TV pull is."""
        m = self.model
        if not isinstance(m, SDFGridField) or self.cfg.sdf_eikonal_weight <= 0 or not self.touched[0]:
            return
        p = m.density
        rows = rows_read(p, self.touched[0])
        grad, term = m.eikonal_rows(rows, float(self.cfg.sdf_eikonal_weight))
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        p.grad[rows] += grad
        self.eikonal_term = term

    @torch.no_grad()
    def holdout_psnr(self) -> float | None:
        if self.val_idx is None:
            return None
        self.model.eval()
        h = self.held
        vals = []
        S = self.cfg.pixel_samples
        step = max(1, 8192 // S)
        for s in range(0, len(self.val_idx), step):
            i = self.val_idx[s:s + step]
            r = render_rays(self.model, *pixel_rays(h, i, subpixel_offsets(len(i), S) if S > 1 else None),
                            self.background())
            vals.append(((pixel_mean(r["rgb"], S).clamp(0, 1) - h.rgb[i]) ** 2).sum())
        self.model.train()
        mse = float(sum(vals)) / (len(self.val_idx) * 3)
        return -10 * math.log10(max(mse, 1e-12))

    def state(self) -> dict:
        return {"spec": json.dumps(self.model.spec()), "model": self.model.state_dict(),
                "opt": self.opt.state_dict(),
                "aux_opt": self.aux_opt.state_dict() if self.aux_opt is not None else {}, "step": self.step, "seconds": self.seconds, "level": self.level,
                "sh_checks_done": self.sh_checks_done, "lr_scale": self.lr_scale, "bg_raw": self.bg_raw.detach(),
                "gen": self.gen.get_state(), "curve": json.dumps(self.curve), "decisions": json.dumps(self.decisions),
                "best": list(self.best), "events": json.dumps(self.events)}

    def restore(self, st: dict) -> None:
        spec = json.loads(st["spec"])
        self.model = build_model(spec).to(self.device)
        self.model.load_state_dict(st["model"])
        self.step, self.seconds, self.level = int(st["step"]), float(st["seconds"]), int(st["level"])
        self.sh_checks_done, self.lr_scale = int(st["sh_checks_done"]), float(st["lr_scale"])
        with torch.no_grad():
            self.bg_raw.copy_(st["bg_raw"])
        self.gen.set_state(st["gen"])
        self.curve, self.decisions = json.loads(st["curve"]), json.loads(st["decisions"])
        self.best = (float(st["best"][0]), int(st["best"][1]))
        self.events = json.loads(st["events"])
        if isinstance(self.model, GridField):
            self.seen, self.seen_info = self.visibility.cells(self.model)
        self.make_optimizer()
        self.opt.load_state_dict(st["opt"])
        if self.aux_opt is not None and st.get("aux_opt"):
            self.aux_opt.load_state_dict(st["aux_opt"])
        self.decide(f"resumed from checkpoint at step {self.step} ({self.seconds:.1f} s of training)")

    def fit(self) -> dict:
        cfg = self.cfg
        if self.checkpoint is not None:
            st = load_checkpoint(self.checkpoint, self.device)
            if st is not None:
                self.restore(st)
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_steps, initial=self.step, desc="[nerf] training", unit="step", leave=False)
        last_ckpt = time.perf_counter()
        samples = []
        stop = _DeferredInterrupt()
        try:
            while True:
                stop.check()  # Ctrl-C / SIGTERM take effect here, between steps, so the checkpoint is whole
                p = self.progress()
                if self.step >= cfg.max_steps:
                    self.stopped_by, self.stop_reason = "step cap", f"reached nerf.max_steps = {cfg.max_steps}"
                    break
                if self.seconds >= cfg.time_budget_s:
                    self.stopped_by = "time budget"
                    if cfg.schedule == "time":
                        self.stop_reason = f"the {cfg.time_budget_s:g} s schedule (nerf.schedule = time) ended"
                    else:
                        self.stop_reason = (f"nerf.time_budget_s = {cfg.time_budget_s:g} s ran out at step "
                                            f"{self.step} of {cfg.max_steps} ({100 * p:.0f} % of the schedule)")
                        self.log(f"[nerf] WARNING: {self.stop_reason}: this result depends on how fast the machine "
                                 "was; raise nerf.time_budget_s or lower nerf.max_steps for a repeatable one")
                    break
                t0 = time.perf_counter()
                if isinstance(self.model, GridField):
                    self.maybe_grow(p)
                    self.maybe_raise_sh(p)
                    if self.step % cfg.occupancy_every == 0:
                        self.update_occupancy()
                self.set_lr(p)
                r = self.train_step()
                self.step += 1
                if r is not None:
                    samples.append(r[1])
                self.seconds += time.perf_counter() - t0
                bar.update(1)
                if self.step % cfg.eval_every == 0:
                    # evaluation time is not training time
                    hp = self.holdout_psnr()
                    train_psnr = -10 * math.log10(max(r[0], 1e-12)) if r else None
                    self.curve.append({"step": self.step, "seconds": round(self.seconds, 3),
                                       "train_psnr_db": train_psnr, "holdout_psnr_db": hp,
                                       "samples_per_ray": float(np.mean(samples[-cfg.eval_every:])) if samples else 0})
                    bar.set_postfix(holdout_db=f"{hp:.2f}" if hp else "-", train_db=f"{train_psnr or 0:.2f}")
                    if hp is not None:
                        if hp > self.best[0] + cfg.early_stop_min_delta_db:
                            self.best = (hp, self.step)
                        elif (p >= cfg.early_stop_after and
                              self.step - self.best[1] >= cfg.early_stop_patience * cfg.eval_every):
                            self.stopped_by = "converged"
                            self.stop_reason = (f"held-out PSNR stopped improving (best {self.best[0]:.2f} dB at "
                                                f"step {self.best[1]})")
                            break
                if self.checkpoint is not None and time.perf_counter() - last_ckpt > cfg.checkpoint_every_s:
                    save_checkpoint(self.checkpoint, self.state())
                    last_ckpt = time.perf_counter()
        except KeyboardInterrupt:
            # not after a second signal: that one may land mid-step, and a torn checkpoint would not
            # resume to the uninterrupted result (the one from the last boundary stays)
            if self.checkpoint is not None and not stop.forced:
                save_checkpoint(self.checkpoint, self.state())
                self.log(f"[nerf] interrupted at step {self.step}: checkpoint saved, a rerun resumes from it")
            raise
        finally:
            stop.restore()
            bar.close()
        self.decide(f"stopped after {self.step} steps, {self.seconds:.1f} s: {self.stop_reason}")
        return {"samples_per_ray": float(np.mean(samples[-200:])) if samples else 0.0}
