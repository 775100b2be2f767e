"""Runs the stages in order, each cached by its key, and writes OUT/report.json."""
from __future__ import annotations

import errno
import importlib
import json
import math
import os
import resource
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Callable

from . import cache
from stages.base import PipelineError, RunInputs, StageContext, StageError

from .config import Config, key_dict, save_config, to_dict

STAGE_ORDER = ("sfm", "rays", "mvs", "nerf", "depth", "fuse", "mesh")


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError("config asks for device 'cuda' but no CUDA device is available; "
                            "use device: auto or cpu")
    return name


class _MemorySampler:
    """Peak resident memory of this process (and its children) while a stage runs."""

    def __init__(self, period_s: float = 0.05):
        self.period_s = period_s
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _rss() -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            return 0

    def _loop(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            self._stop.wait(self.period_s)

    def __enter__(self):
        self._maxrss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        self.peak = self._rss()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        if maxrss > self._maxrss0:  # a new process-wide peak was set during this stage
            self.peak = max(self.peak, maxrss)
        return False


def _sigterm_to_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _finite_or_none(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def write_report(path: Path, report: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_finite_or_none(report), indent=2, default=str))
    os.replace(tmp, path)


def load_stage(name: str):
    """The stage module, or None while it is not built (absent, or a package with no ``run`` yet)."""
    try:
        mod = importlib.import_module(f"stages.{name}")
    except ModuleNotFoundError as e:
        if e.name in (f"stages.{name}",):
            return None
        raise
    return mod if hasattr(mod, "run") else None


def reconstruct(run: RunInputs, workspace: Path, cfg: Config, force: tuple = (), from_stage: str | None = None,
                until: str | None = None, log: Callable[[str], None] = print) -> dict:
    """Run the stages up to ``until`` (all by default); returns the report."""
    workspace = Path(workspace)
    for s in list(force) + [from_stage, until]:
        if s is not None and s not in STAGE_ORDER:
            raise PipelineError(f"unknown stage '{s}' (stages: {', '.join(STAGE_ORDER)})")
    order = list(STAGE_ORDER[: STAGE_ORDER.index(until) + 1] if until else STAGE_ORDER)
    start_forced = STAGE_ORDER.index(from_stage) if from_stage else len(STAGE_ORDER)
    if cfg.mesh.frame == "input" and run.poses is None:
        from .config import ConfigError

        raise ConfigError("mesh.frame=input keeps the frame of the cameras given with --poses, and none were given: "
                          "pass --poses, or use mesh.frame=auto (levelled without --poses)")
    device = resolve_device(cfg.device)
    old_handler = signal.getsignal(signal.SIGTERM)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _sigterm_to_interrupt)
    try:
        with cache.WorkspaceLock(workspace):
            cache.clean_stale(workspace)
            save_config(cfg, workspace / "config.yaml")
            report: dict = {"workspace": str(workspace.resolve()), "photos": str(run.image_dir),
                            "device": device, "status": "running", "stages": {},
                            "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
            report_path = workspace / "report.json"
            keys: dict[str, str] = {}
            t_run = time.perf_counter()
            for name in order:
                mod = load_stage(name)
                if mod is None:
                    log(f"[{name}] not built yet: stopping after {order[order.index(name) - 1]}")
                    break
                section = getattr(cfg, mod.SECTION)
                upstream = {r: keys[r] for r in mod.REQUIRES}
                extra = mod.key_extra(run) if hasattr(mod, "key_extra") else {}
                key = cache.stage_key(name, mod.VERSION, key_dict(section), upstream, extra)
                final = workspace / name
                manifest = cache.read_manifest(final)
                forced = name in force or STAGE_ORDER.index(name) >= start_forced
                t0 = time.perf_counter()
                if manifest is not None and manifest.get("key") == key and not forced:
                    figures = manifest.get("figures", {})
                    # the figures of the run that computed it, so that an all-cached rerun's report still
                    # says what each stage costs (and this run's own seconds beside them)
                    entry = {"seconds": round(time.perf_counter() - t0, 3), "cached": True,
                             "peak_rss_mb": manifest.get("peak_rss_mb"),
                             "compute_seconds": round(manifest["seconds"], 3) if manifest.get("seconds") else None}
                    log(f"[{name}] cached ({manifest.get('seconds', 0):.1f} s when computed)")
                else:
                    if manifest is None and final.exists():
                        log(f"[{name}] previous artifacts are incomplete or corrupt: recomputing")
                    tmp = cache.tmp_dir_for(workspace, name)
                    shutil.rmtree(tmp, ignore_errors=True)
                    tmp.mkdir(parents=True)
                    resume = workspace / ".resume" / f"{name}-{key[:16]}"
                    for old in (workspace / ".resume").glob(f"{name}-*"):
                        if old != resume:
                            shutil.rmtree(old, ignore_errors=True)
                    ctx = StageContext(name=name, config=section, inputs={r: workspace / r for r in mod.REQUIRES},
                                       out_dir=tmp, run=run, device=device, log=log, workspace=workspace,
                                       resume_dir=resume)
                    log(f"[{name}] running")
                    committed = False
                    try:
                        with _MemorySampler() as mem:
                            figures = mod.run(ctx) or {}
                        seconds = time.perf_counter() - t0
                        cache.commit_stage(tmp, final, {"stage": name, "version": mod.VERSION, "key": key,
                                                        "config": to_dict(section), "upstream": upstream,
                                                        "figures": figures, "seconds": seconds,
                                                        "peak_rss_mb": round(mem.peak / 2**20, 1)})
                        committed = True
                        shutil.rmtree(resume, ignore_errors=True)
                    except BaseException as e:
                        report["status"] = "interrupted" if isinstance(e, KeyboardInterrupt) else "failed"
                        report["failed_stage"] = name
                        report["stages"][name] = {"seconds": round(time.perf_counter() - t0, 3),
                                                  "cached": False, "peak_rss_mb": None, "failed": True}
                        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
                            shutil.rmtree(tmp, ignore_errors=True)  # give the space back before reporting
                            err = StageError(
                                f"[{name}] the disk is full while writing into {workspace} ({e}). Finished "
                                f"stages are kept ({', '.join(keys) or 'none yet'}); free some space (or pass "
                                "another --out) and run the same command again: it resumes here.")
                            report["error"] = str(err)
                            try:
                                write_report(report_path, report)
                            except OSError:
                                pass
                            raise err from e
                        report["error"] = str(e) or type(e).__name__
                        try:
                            write_report(report_path, report)
                        except OSError:  # a report that cannot be written must not hide the real error
                            pass
                        raise
                    finally:
                        if not committed:
                            shutil.rmtree(tmp, ignore_errors=True)
                    entry = {"seconds": round(seconds, 3), "cached": False,
                             "peak_rss_mb": round(mem.peak / 2**20, 1), "compute_seconds": round(seconds, 3)}
                    log(f"[{name}] done in {seconds:.1f} s, peak {entry['peak_rss_mb']:.0f} MB")
                keys[name] = key
                report["stages"][name] = entry
                report[name] = figures
                write_report(report_path, report)
            if run.truth is not None and "sfm" in keys:
                from .evaluate import sfm_pose_error

                report.setdefault("sfm", {})["pose_error"] = sfm_pose_error(workspace / "sfm", run.truth)
                pe = report["sfm"]["pose_error"]
                if "rotation_error_deg_median" in pe:
                    log(f"[sfm] pose error against truth: median rotation {pe['rotation_error_deg_median']:.3f} deg, "
                        f"median centre {100 * pe['center_error_rel_median']:.3f} % of extent "
                        f"({pe['images_compared']} images)")
            if run.truth_mesh is not None and run.truth is not None and "mesh" in keys:
                from .evaluate import mesh_error_against_truth

                err = mesh_error_against_truth(workspace, run.truth_mesh, run.truth, cfg.mesh.evaluation_threshold,
                                               cfg.mesh.evaluation_crop_margin)
                report["mesh"]["error"] = err
                if "chamfer" in err:
                    log(f"[mesh] error against truth: Chamfer {err['chamfer']:.5g} "
                        f"({100 * err['chamfer_rel_diagonal']:.3f} % of the diagonal), F-score "
                        f"{err['fscore']:.3f} at {err['threshold']:.4g}")
            report["status"] = "ok"
            report["seconds_total"] = round(time.perf_counter() - t_run, 3)
            write_report(report_path, report)
            try:
                from .report_html import write_report_html

                log(f"report page: {write_report_html(workspace)}")
            except Exception as e:  # the page is a view of report.json: never fail a finished run for it
                log(f"warning: report.html not written ({type(e).__name__}: {e})")
            _print_summary(report, log)
            return report
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, old_handler)


def _print_summary(report: dict, log) -> None:
    log("stage      seconds  this run          peak MB")
    for name, e in report["stages"].items():
        peak = "-" if e.get("peak_rss_mb") is None else f"{e['peak_rss_mb']:.0f}"
        took = e.get("compute_seconds") if e.get("compute_seconds") is not None else e["seconds"]
        now = f"cached ({e['seconds']:.2f} s)" if e.get("cached") else "computed"
        log(f"{name:<9}{took:>9.2f}  {now:<16}  {peak:>7}")
