"""BENCHMARKS.md and the speed-against-error plots, written from bench/results.json only."""
from __future__ import annotations

import json

import math
from pathlib import Path

from bench.registry import ABLATION_SCENES, LISTS, SCENES, SUITE_METHODS, SUITE_SCENES, outputs

ROOT = Path(__file__).resolve().parent.parent
PLOTS = ROOT / "bench" / "plots"

METHOD_ORDER = ["ours", "ours-sfm", "fixed", "vanilla", "sgbm", "nerfacto"]
BASELINES = ["fixed", "vanilla", "sgbm", "nerfacto"]


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both axes (lower seconds, lower error)."""
    out = []
    for i, (s, e) in enumerate(points):
        if s is None or e is None or not (math.isfinite(s) and math.isfinite(e)):
            continue
        dominated = any(j != i and s2 is not None and e2 is not None and s2 <= s and e2 <= e and (s2 < s or e2 < e)
                        for j, (s2, e2) in enumerate(points))
        if not dominated:
            out.append(i)
    return out


def _f(x, fmt="{:.2f}", none="–"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return fmt.format(x)


def _label(r):
    m = r["method"] if r["preset"] == "balanced" else f"{r['method']} ({r['preset']})"
    return m


def _rows(res, scene):
    rows = [r for r in res["runs"] if r["scene"] == scene and r.get("list") == res.get("list")]
    return sorted(rows, key=lambda r: (METHOD_ORDER.index(r["method"]) if r["method"] in METHOD_ORDER else 99,
                                       r["preset"], r["budget_s"]))


def plot_scene(res, scene, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in _rows(res, scene) if r.get("status") == "ok"]
    written = []
    for metric, label, fname, lower_better in (
            ("psnr_heldout_db", "held-out PSNR (dB)", "psnr", False),
            ("chamfer_rel_diagonal", "Chamfer (% of bbox diagonal)", "chamfer", True)):
        pts = [(r.get("seconds_to_mesh_after_rays") if metric != "psnr_heldout_db" else r.get("nerf_train_seconds")
                or r.get("seconds_to_mesh_after_rays"), r.get(metric)) for r in rows]
        keep = [i for i, (s, v) in enumerate(pts) if s is not None and v is not None]
        if not keep:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
        by_method: dict[str, list] = {}
        for i in keep:
            by_method.setdefault(_label(rows[i]), []).append(i)
        for m, idx in by_method.items():
            idx = sorted(idx, key=lambda i: pts[i][0])
            ys = [pts[i][1] * (100 if metric == "chamfer_rel_diagonal" else 1) for i in idx]
            ax.plot([pts[i][0] for i in idx], ys, "o-", label=m)
        # the front is over "lower time, better error" for every method together
        err = [(pts[i][0], (pts[i][1] if lower_better else -pts[i][1])) for i in keep]
        front = sorted((keep[k] for k in pareto_front(err)), key=lambda i: pts[i][0])
        ax.plot([pts[i][0] for i in front], [pts[i][1] * (100 if metric == "chamfer_rel_diagonal" else 1) for i in front],
                "k--", lw=1, alpha=0.6, label="Pareto front")
        ax.scatter([pts[i][0] for i in front], [pts[i][1] * (100 if metric == "chamfer_rel_diagonal" else 1)
                                                for i in front], s=120, facecolors="none", edgecolors="k")
        ax.set_xscale("log")
        ax.set_xlabel("seconds (NeRF training for PSNR; nerf+depth+fuse+mesh for Chamfer)")
        ax.set_ylabel(label)
        ax.set_title(f"{scene}: {label} against seconds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"{scene}_{fname}.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def _ratios(rows) -> list[str]:
    """Ours against each baseline within this run: same scene, nearest budget."""
    ours = [r for r in rows if r["method"] == "ours" and r["preset"] == "balanced" and r.get("status") == "ok"]
    lines = []
    for r in rows:
        if r["method"] not in BASELINES or r.get("status") != "ok" or not ours:
            continue
        o = min(ours, key=lambda x: abs(math.log((x["budget_s"] or 1) / (r["budget_s"] or 60))))
        parts = []
        if r.get("psnr_heldout_db") is not None and o.get("psnr_heldout_db") is not None:
            parts.append(f"PSNR {o['psnr_heldout_db'] - r['psnr_heldout_db']:+.2f} dB")
        if r.get("chamfer") and o.get("chamfer"):
            parts.append(f"Chamfer ×{o['chamfer'] / r['chamfer']:.2f}")
        if r.get("fscore") is not None and o.get("fscore") is not None:
            parts.append(f"F {o['fscore'] - r['fscore']:+.3f}")
        to, tb = o.get("seconds_to_mesh_after_rays"), r.get("seconds_to_mesh_after_rays")
        if r["method"] in ("vanilla", "nerfacto"):
            to, tb = o.get("nerf_train_seconds"), r.get("nerf_train_seconds")
        if to and tb:
            parts.append(f"time ×{to / tb:.2f}")
        if r.get("nerf_param_mb") and o.get("nerf_param_mb"):
            parts.append(f"parameters ×{o['nerf_param_mb'] / r['nerf_param_mb']:.2f}")
        if r.get("peak_rss_mb") and o.get("peak_rss_mb"):
            parts.append(f"peak memory ×{o['peak_rss_mb'] / r['peak_rss_mb']:.2f}")
        if parts:  # a field-less `ours` and a PSNR-only peer share no figure
            lines.append(f"- ours {o['budget_s']} s vs {_label(r)} {r['budget_s']} s: " + ", ".join(parts))
    return lines


def _measured_when(rows: list) -> str:
    """When the rows were measured and how fast the machine was then (bench.run.speed_probe)."""
    probes = [r["speed_probe_s"] for r in rows if r.get("speed_probe_s")]
    when = sorted(r["finished_at"] for r in rows if r.get("finished_at"))
    untimed = sum(1 for r in rows if r.get("status") == "ok" and not r.get("speed_probe_s"))
    text = "\nMeasured "
    text += f"{when[0]} to {when[-1]}" if when else "at times not recorded"
    if probes:
        text += f"; speed probe {min(probes):.3f}–{max(probes):.3f} s (lower is faster)"
        if max(probes) > 1.3 * min(probes):
            text += (f": the machine's speed varied by ×{max(probes) / min(probes):.2f} between these rows, "
                     "so compare their times with that in mind")
    if untimed:
        text += f"; {untimed} rows come from runs before the probe existed (not comparable for speed drift)"
    return text + "."


def _short_error(text: str) -> str:
    """The exception line of a job's error (its traceback's last frame), fit for a table cell."""
    parts = [p.strip() for p in text.split(" | ") if p.strip()]
    last = next((p for p in reversed(parts) if "Error:" in p or "Exception:" in p), parts[-1] if parts else text)
    last = last.split("Error: ", 1)[-1] if "StageError" in last else last
    return last.replace("|", "/")[:300]


SUITE_METHOD_ORDER = ["ours", "field", "field-fill4", "mvs-320", "sgbm", "nerf", "nerf-ds", "fixed"]


def _median(xs):
    xs = sorted(x for x in xs if x is not None)
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def suite_tables(res: dict) -> list[str]:
    """The Robovision suite: one row per capture and method, then each method's median and worst."""

    runs = [r for r in res.get("runs", []) if r.get("list") == res.get("list") and r["scene"] in SUITE_SCENES]
    if not runs:
        return []
    L = ["## robovision suite", "", "Regenerate: `make bench-suite`.", "",
         "Eight real objects on one calibrated 12-camera ring (photos 1280x1024, no masks), each with its PMVS "
         "reference cloud; judged by the median over the eight. Methods: " + "; ".join(
             f"`{m}`: {' '.join(SUITE_METHODS[m]) or 'the defaults'}" for m in SUITE_METHODS if m != "fixed")
         + "; `fixed`: the nerf row with a fixed 192³ grid; `sgbm`: OpenCV semi-global matching on rectified "
         "neighbour pairs at 320x256, fused the same way (it finds no depth on this ring: neighbouring cameras "
         "are 30° apart, so at the object's distance the disparities exceed the image width). The `ours` rows were "
         "measured when `nerf.model=auto` trained no field without masks: they are the plane sweep alone, at full "
         "size (the defaults now train a field on every capture: the `field` rows, at 320x256). Chamfer is % of the reference's diagonal over the "
         "mesh surface some camera sees (the reference cloud has only what PMVS saw); `all` counts every part of "
         "the mesh. `to mesh` is nerf + depth + fuse + mesh seconds. Gap = training-view PSNR − held-out PSNR.", ""]
    methods = [m for m in SUITE_METHOD_ORDER if any(r["method"] == m for r in runs)]
    for m in methods:
        rows = {r["scene"]: r for r in runs if r["method"] == m}
        L += [f"### {m}", "",
              "| capture | to mesh s | Chamfer % | Chamfer % (all) | F@1% | held-out PSNR dB | gap dB | watertight | "
              "units | box from |",
              "|---|---:|---:|---:|---:|---:|---:|---|---|---|"]
        ok = []
        for scene in SUITE_SCENES:
            r = rows.get(scene)
            if r is None:
                L.append(f"| {scene[3:]} | not run |" + " |" * 8)
                continue
            if r.get("status") != "ok":
                L.append(f"| {scene[3:]} | failed: {_short_error(r.get('error', ''))[:110]} |" + " |" * 8)
                continue
            ok.append(r)
            gap = (r["psnr_train_db"] - r["psnr_heldout_db"]) if r.get("psnr_train_db") is not None and \
                r.get("psnr_heldout_db") is not None else None
            L.append("| " + " | ".join([
                scene[3:], _f(r.get("seconds_to_mesh_after_rays"), "{:.0f}"),
                _f(_pct(r.get("chamfer_rel_diagonal"))), _f(_pct(r.get("chamfer_rel_diagonal_all"))),
                _f(r.get("fscore"), "{:.3f}"), _f(r.get("psnr_heldout_db")), _f(gap),
                {True: "yes", False: "no"}.get(r.get("watertight"), "–"), r.get("units") or "–",
                r.get("box_source") or "–"]) + " |")
        if ok:
            ch = [r.get("chamfer_rel_diagonal") for r in ok]
            worst = max((c for c in ch if c is not None), default=None)
            L.append("| **median** | " + " | ".join([
                _f(_median([r.get("seconds_to_mesh_after_rays") for r in ok]), "{:.0f}"),
                _f(_pct(_median(ch))), _f(_pct(_median([r.get("chamfer_rel_diagonal_all") for r in ok]))),
                _f(_median([r.get("fscore") for r in ok]), "{:.3f}"),
                _f(_median([r.get("psnr_heldout_db") for r in ok])), "", f"{sum(bool(r.get('watertight')) for r in ok)}"
                f"/{len(ok)}", "", ""]) + " |")
            L.append(f"| **worst** | {_f(max((r.get('seconds_to_mesh_after_rays') or 0) for r in ok), '{:.0f}')} | "
                     f"{_f(_pct(worst))} |" + " |" * 7)
        L += [_measured_when(list(rows.values())), ""]
    return L + ablation_table(res) + issue37_ablation(res)


ISSUE37_ROWS = [("sweep alone (the mvs depths, no field)", "mvs-320"), ("field alone", "abl37-field"),
                ("+ automatic masks", "abl37-masks"), ("+ sweep initialisation", "abl37-seed"),
                ("+ sweep initialisation + depth prior", "abl37-prior"),
                ("+ sweep initialisation + depth prior, the depths no photo judges dropped", "abl37-judged"),
                ("+ sweep initialisation + depth prior + SDF", "abl37-sdf"),
                ("all: the defaults (seed, prior, outside grid, the mvs depths fused)", "field"),
                ("all + automatic masks (the mvs depths fused inside them)", "field-masks")]


# depth.refine_search became 'surface' here (before, every field's depths were refined with 'ray'); rows
# measured since record it
REFINE_SURFACE_SINCE = "2026-12-24 12:26"  # commit 288c538


def _refinement(rows: list[dict]) -> str:
    """The depth refinement a row's fields' depths had: recorded, or the default of when it ran."""
    if not any(r.get("nerf_model") not in (None, "none") for r in rows):
        return "–"
    kinds = {r.get("depth_refine_search") or ("surface" if (r.get("finished_at") or "") >= REFINE_SURFACE_SINCE
                                              else "ray") for r in rows}
    return ", ".join(sorted(kinds))


def issue37_ablation(res: dict) -> list[str]:
    """Issue 37's ablation on the suite: the field alone, then one lever at a time, at the field rows'
    320x256, 128 voxels and 500 steps."""
    runs = {(r["scene"], r["method"]): r for r in res.get("runs", [])
            if r.get("list") == res.get("list") and r["scene"] in SUITE_SCENES and r.get("status") == "ok"}
    if not any(m == "abl37-field" for _, m in runs):
        return []
    L = ["### the field's levers (issue 37)", "",
         "All eight captures at 320x256, 128 voxels, 500 steps, no texture. Object PSNR: inside the reference's "
         "outline, against the photo (the masked fields' whole-photo PSNR is set by the masks' edge on white). "
         "Gap = training − held-out (whole photo). Seconds: mvs to mesh. The field's depths refined by: "
         "`depth.refine_search` (`surface`, the default since 2026-12-24: "
         "docs/notes/2026-12-24-the-field-refined-along-its-own-surface.md; the mvs depths, which the "
         "defaults fuse without masks, are not refined). "
         "(docs/notes/2026-12-24-automatic-masks-and-the-fields-levers.md)", "",
         "| row | method | median Chamfer % | worst % | median F@1% | held-out PSNR dB (photo) | "
         "held-out PSNR dB (object) | gap dB | seconds | the field's depths refined by |",
         "|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for label, m in ISSUE37_ROWS:
        rows = [runs[(s, m)] for s in SUITE_SCENES if (s, m) in runs] if m else []
        if not rows:
            L.append(f"| {label} | {m or 'not built'} |" + " – |" * 8)
            continue
        ch = [r.get("chamfer_rel_diagonal") for r in rows]
        gaps = [r["psnr_train_db"] - r["psnr_heldout_db"] for r in rows
                if r.get("psnr_train_db") is not None and r.get("psnr_heldout_db") is not None]
        L.append("| " + " | ".join([
            label, f"`{m}`" + (f" ({len(rows)}/8)" if len(rows) < 8 else ""), _f(_pct(_median(ch))),
            _f(_pct(max(c for c in ch if c is not None))), _f(_median([r.get("fscore") for r in rows]), "{:.3f}"),
            _f(_median([r.get("psnr_heldout_db") for r in rows])),
            _f(_median([r.get("psnr_heldout_object_db") for r in rows])), _f(_median(gaps)),
            _f(_median([r.get("seconds_to_mesh_after_rays") for r in rows]), "{:.0f}"),
            _refinement(rows)]) + " |")
    methods = [m for _, m in ISSUE37_ROWS if m and any((s, m) in runs for s in SUITE_SCENES)]
    L += ["", "Chamfer % of the diagonal per capture:", "",
          "| capture | " + " | ".join(f"`{m}`" for m in methods) + " |", "|---|" + "---:|" * len(methods)]
    for scene in SUITE_SCENES:
        L.append(f"| {scene[3:]} | " + " | ".join(
            _f(_pct(runs[(scene, m)].get("chamfer_rel_diagonal"))) if (scene, m) in runs else "–" for m in methods) + " |")
    return L + [""] + issue37_per_capture(runs)


def issue37_per_capture(runs: dict, method: str = "field") -> list[str]:
    """The defaults per capture against issue 37's targets (Chamfer <= 1.5 %, gap <= 2 dB), and where the
    Chamfer goes: precision (the mesh within 1 % of the diagonal of the reference) against recall (the
    reference within 1 % of the mesh). The references are partial scans: mesh beyond them counts as error."""
    rows = [(s, runs[(s, method)]) for s in SUITE_SCENES if (s, method) in runs]
    if not rows:
        return []
    L = [f"The defaults (`{method}`) per capture against the targets (Chamfer <= 1.5 %, gap <= 2 dB); precision and "
         "recall at 1 % of the diagonal (docs/notes/2026-12-24-the-sdf-and-the-evidence-for-the-depths.md).", "",
         "| capture | Chamfer % | precision | recall | held-out PSNR dB (photo / object) | gap dB | what the figures say |",
         "|---|---:|---:|---:|---:|---:|---|"]
    for scene, r in rows:
        ch, p, rc = r.get("chamfer_rel_diagonal"), r.get("precision"), r.get("recall")
        gap = (r["psnr_train_db"] - r["psnr_heldout_db"]) if r.get("psnr_train_db") is not None and \
            r.get("psnr_heldout_db") is not None else None
        said = []
        if ch is not None and ch > 0.015 and p is not None and rc is not None and rc >= 0.9 and p < rc:
            said.append(f"Chamfer over the target: {100 * (1 - p):.0f} % of the mesh lies beyond 1 % of the reference, "
                        f"which the mesh covers to {100 * rc:.0f} %")
        if gap is not None and gap > 2.0 and r.get("psnr_heldout_object_db") is not None:
            said.append(f"gap over the target: the held-out error lies off the object (the object "
                        f"{r['psnr_heldout_object_db'] - r['psnr_heldout_db']:.1f} dB above the whole photo)")
        L.append(f"| {scene[3:]} | {_f(_pct(ch))} | {_f(p, '{:.3f}')} | {_f(rc, '{:.3f}')} | "
                 f"{_f(r.get('psnr_heldout_db'))} / {_f(r.get('psnr_heldout_object_db'))} | {_f(gap)} | "
                 f"{'; '.join(said) or 'within the targets'} |")
    return L + [""]


def ablation_table(res: dict) -> list[str]:
    """The regulariser ablation on the suite: per capture, the field alone and with each regulariser."""

    methods = [m for m in SUITE_METHODS if m.startswith("abl-")]
    runs = {(r["scene"], r["method"]): r for r in res.get("runs", [])
            if r.get("list") == res.get("list") and r["method"] in methods and r.get("status") == "ok"}
    if not runs:
        return []
    L = ["### regulariser ablation", "",
         "The `nerf` row's field (photos at 320x256, 60 s) alone and with each regulariser, side by side in one "
         "run, on four of the eight captures: " + "; ".join(
             f"`{m}`: {' '.join(SUITE_METHODS[m][len(SUITE_METHODS['abl-none']):]) or 'none'}" for m in methods)
         + ". Chamfer % of the diagonal (mesh from the field's depths); held-out PSNR dB; gap = training − held-out.",
         "", "| capture | " + " | ".join(f"{m[4:]} Chamfer % | {m[4:]} PSNR | {m[4:]} gap" for m in methods) + " |",
         "|---|" + "---:|" * (3 * len(methods))]
    cols = {m: [] for m in methods}
    for scene in ABLATION_SCENES:
        cells = []
        for m in methods:
            r = runs.get((scene, m))
            gap = (r["psnr_train_db"] - r["psnr_heldout_db"]) if r and r.get("psnr_train_db") is not None \
                and r.get("psnr_heldout_db") is not None else None
            cells += [_f(_pct(r.get("chamfer_rel_diagonal"))) if r else "–",
                      _f(r.get("psnr_heldout_db")) if r else "–", _f(gap)]
            if r:
                cols[m].append((r.get("chamfer_rel_diagonal"), r.get("psnr_heldout_db"), gap))
        L.append(f"| {scene[3:]} | " + " | ".join(cells) + " |")
    L.append("| **median** | " + " | ".join(
        f"{_f(_pct(_median([c[0] for c in cols[m]])))} | {_f(_median([c[1] for c in cols[m]]))} | "
        f"{_f(_median([c[2] for c in cols[m]]))}" for m in methods) + " |")
    return L + [""]


def _pct(x):
    return None if x is None else 100 * x


def engine_table(path: Path | None = None) -> list[str]:
    """The NeRF engine's throughput from bench/engine.json (`python -m bench.engine`), if measured."""
    path = Path(path or ROOT / "bench" / "engine.json")
    if not path.exists():
        return []
    e = json.loads(path.read_text())
    rows = e.get("rows", [])
    L = ["## NeRF engine throughput", "",
         f"`python -m bench.engine` ({e.get('measured')}, {e.get('cpus')} CPUs): the sample's rays (24 views 400x300, "
         f"masks), the balanced grid at its finest level, {e.get('steps')} training steps after 20 of warm-up, then one "
         "held-out view rendered; every row in its own process, in one run of the script"
         + (f", each case {e['rounds']} times in alternating order and every figure the median of its "
            f"{e['rounds']}" if e.get("rounds", 1) > 1 else "")
         + " (this machine's speed drifts by up to 1.7x within an hour: compare rows, not runs). `kernels`: torch = the pure-torch reference, fused "
         "= the compiled C++ kernels (the whole march-and-composite render and its backward, trilinear reads, "
         "row-sparse Adam). `busy` = one busy-loop process beside it. Depth-stage rays/s: the depth stage's own "
         "render (colour, both depths, the surface normal).", "",
         "| kernels | OpenMP wait | threads | busy | steps/s | train samples/s | train rays/s | render rays/s | "
         "depth-stage rays/s | depth / train rays |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        depth = r.get("depth_rays_per_s")
        L.append(f"| {r.get('kernels', 'torch')} | {r['omp_wait_policy'].lower()} | {r['threads']} | "
                 f"{r['busy_neighbours']} | {r['steps_per_s']:.2f} | {r['train_samples_per_s'] / 1e3:.0f} k | "
                 f"{r['train_rays_per_s'] / 1e3:.1f} k | {r['render_rays_per_s'] / 1e3:.1f} k | "
                 + (f"{depth / 1e3:.1f} k | {depth / r['train_rays_per_s']:.1f}x |" if depth else "- | - |"))
    base = next((r for r in rows if r.get("kernels") == "torch" and r["omp_wait_policy"] == "PASSIVE"
                 and r["threads"] == 2 and not r["busy_neighbours"]), None)
    best = next((r for r in rows if r.get("kernels") == "fused" and r["omp_wait_policy"] == "PASSIVE"
                 and r["threads"] == 2 and not r["busy_neighbours"]), None)
    spin = next((r for r in rows if r.get("kernels") == "torch" and r["omp_wait_policy"] == "ACTIVE"
                 and r["threads"] == 2 and not r["busy_neighbours"]), None)
    if base and best:
        L += ["", f"Fused against torch (sleeping threads, 2 threads, quiet): training samples/s "
                  f"{best['train_samples_per_s'] / base['train_samples_per_s']:.1f}x"
                  + (f"; against the torch path as it ran before (spinning threads): "
                     f"{best['train_samples_per_s'] / spin['train_samples_per_s']:.1f}x" if spin else "") + "."]
    return L + [""]


def loaded_table(path: Path | None = None) -> list[str]:
    """The sample quiet and beside a busy process, from bench/loaded.json (`python -m bench.loaded`)."""
    path = Path(path or ROOT / "bench" / "loaded.json")
    if not path.exists():
        return []
    e = json.loads(path.read_text())
    rows = e.get("rows", [])
    L = ["## The sample on a quiet and on a loaded machine", "",
         f"`python -m bench.loaded` ({e.get('measured')}): `make reconstruct`'s built-in sample through the CLI "
         "(SfM poses, balanced preset), once quiet and once beside one busy-loop process, each in a fresh workspace. "
         "Training runs on steps, so the load may change the seconds, not the result.", "",
         "| busy | wall s | nerf s | depth s | steps | stopped by | held-out dB | F | Chamfer % diag | faces | "
         "cameras | mesh |", "|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|"]
    for r in rows:
        st = r.get("stage_seconds", {})
        L.append(f"| {r['busy_neighbours']} | {r['wall_seconds']:.0f} | {st.get('nerf', 0):.0f} | "
                 f"{st.get('depth', 0):.0f} | {r.get('nerf_steps')} | {r.get('nerf_stopped_by')} | "
                 f"{r.get('holdout_psnr_db') or 0:.2f} | {r.get('fscore') or 0:.4f} | "
                 f"{100 * (r.get('chamfer_rel_diagonal') or 0):.3f} | {r.get('faces')} | "
                 f"{r['cameras_sha256'][:10]} | {r['mesh_sha256'][:10]} |")
    if len(rows) == 2:
        same = rows[0]["mesh_sha256"] == rows[1]["mesh_sha256"]
        cams = rows[0]["cameras_sha256"] == rows[1]["cameras_sha256"]
        L += ["", f"F differs by {abs((rows[0].get('fscore') or 0) - (rows[1].get('fscore') or 0)):.4f} (target: within "
                  f"0.02); the mesh files are {'bit-identical' if same else 'not identical'}"
              + ("." if same or cams else ": the SfM cameras already differ (COLMAP's multi-threaded mapping under "
                 "load); from given cameras on, the stages repeat the same surface to float noise (tests/pipeline/test_faults.py).")]
    return L + [""]



def _bench_json(path: Path | None, default_name: str) -> dict | None:
    """A side benchmark's figures (bench/<name>.json unless a path is given); None where it was never run."""
    path = Path(path or ROOT / "bench" / default_name)
    return json.loads(path.read_text()) if path.exists() else None


def cad_table(path: Path | None = None) -> list[str]:
    """The CAD deliverable from bench/cad.json (`python -m bench.cad`): decimation, STL and STEP validity,
    FreeCAD's own check and its seconds."""
    e = _bench_json(path, "cad.json")
    if e is None:
        return []
    L = ["## CAD deliverable", "",
         f"`python -m bench.cad` ({e.get('measured')}): `--cad` (20 000 faces, planar regions snapped flat unless "
         "`mesh.planes.flatten=false`) from the bench's cached workspaces, "
         "the mesh stage rerun; FreeCAD 0.20 (`freecadcmd`, bench/freecad_check.py) turns `mesh_cad.stl` into a "
         "solid (Part.makeShapeFromMesh, makeSolid, isValid) and reads `mesh.step`. Targets: deviation mean <= 0.1 %, "
         "max <= 0.3 % of the diagonal; FreeCAD <= 30 s each.", "",
         "| scene | overrides | planes (first / last pass) | full faces | mesh.stl solid | CAD max % | CAD mean % | mesh_cad.stl solid | STEP valid | "
         "STEP faces (planar regions) | STEP s (write) | FreeCAD STL->solid | s | FreeCAD STEP read | s | Chamfer % | flatness |",
         "|---|---|---:|---:|---|---:|---:|---|---|---:|---:|---|---:|---|---:|---:|---|"]
    for r in e.get("rows", []):
        fc = r.get("freecad", {})
        st, sp = fc.get("stl", {}), fc.get("step", {})
        step = r.get("step") or {}
        L.append(f"| {r['scene']} | {' '.join(r.get('sets') or []) or '-'} | {r.get('planes', '-')} | {r.get('faces_full')} | "
                 f"{(r.get('stl_check') or {}).get('valid_solid')} | {r.get('deviation_max_pct', 0):.3f} | "
                 f"{r.get('deviation_mean_pct', 0):.4f} | {(r.get('cad_stl_check') or {}).get('valid_solid')} | "
                 f"{step.get('valid')} | {step.get('faces', '-')} ({(step.get('planar_faces') or {}).get('planes', 0)}) | "
                 f"{step.get('seconds', '-')} | {st.get('solid_valid', fc.get('skipped', '-'))} | "
                 f"{st.get('seconds', '-')} | {sp.get('valid', '-')} | {sp.get('seconds', '-')} | "
                 f"{r.get('chamfer_pct', float('nan')):.3f} | {(r.get('planarity') or '-').replace('all planar faces: ', '')} |")
    return L + [""]


def scale_table(path: Path | None = None) -> list[str]:
    """Seconds and memory per stage against the photo count, from bench/scale.json (`make bench-scale`)."""
    e = _bench_json(path, "scale.json")
    if e is None:
        return []
    stages = ("sfm", "rays", "mvs", "nerf", "depth", "fuse", "mesh")
    L = ["## Growth with the number of photos", "",
         f"`make bench-scale` ({e.get('measured')}): the synthetic turntable at {e['size'][0]}x{e['size'][1]}, "
         f"its true cameras, preset `{e.get('preset')}`, each case in its own process; seconds computed per stage "
         "(peak memory of the stage in MB), and per stage the exponent of seconds against photos x pixels.", "",
         "![scale](bench/plots/scale.png)", ""]
    for name, v in e.get("variants", {}).items():
        L += [f"### {name}", "", "| views | MP | " + " | ".join(stages) + " | depth maps | F | wall s |",
              "|---:|---:|" + "---:|" * len(stages) + "---:|---:|---:|"]
        for r in v["rows"]:
            cells = [f"{r['seconds'].get(k, 0):.1f} ({r['peak_rss_mb'].get(k) or 0:.0f})" for k in stages]
            L.append(f"| {r['views']} | {r['megapixels']:.1f} | " + " | ".join(cells) +
                     f" | {r.get('depth_views')} | {r.get('fscore') or 0:.3f} | {r['wall_seconds']:.0f} |")
        ex = v.get("exponents", {})
        L += ["| exponent | | " + " | ".join(f"{ex[k]:.2f}" if k in ex else "-" for k in stages) + " | | | |", ""]
    big = _bench_json(None if path is None else Path(path).with_name("scale_200.json"), "scale_200.json")
    if big is not None:
        r = big
        cells = [f"{r['seconds'].get(k, 0):.1f} ({r['peak_rss_mb'].get(k) or 0:.0f})" for k in stages]
        L += [f"### {r['views']} views at {r['width']}x{r['height']} (bench/scale_200.json, by hand: "
              f"`{' '.join(r.get('sets', []))}`, preset `{r.get('preset')}`)", "",
              "| views | MP | " + " | ".join(stages) + " | depth maps | F | wall s |",
              "|---:|---:|" + "---:|" * len(stages) + "---:|---:|---:|",
              f"| {r['views']} | {r['megapixels']:.1f} | " + " | ".join(cells) +
              f" | {r.get('depth_views')} | {r.get('fscore') or 0:.3f} | {r['wall_seconds']:.0f} |",
              "", f"Peak memory of the whole run {max(r['peak_rss_mb'].values()) / 1024:.1f} GB (the 16 GiB target).", ""]
    return L


def batch_table(path: Path | None = None) -> list[str]:
    """Folders on a local two-worker Ray cluster against one by one, from bench/batch.json (`python -m bench.batch`)."""
    e = _bench_json(path, "batch.json")
    if e is None:
        return []
    L = ["## Batch on Ray", "",
         f"`python -m bench.batch` ({e.get('date')}): {e['folders']} synthetic folders of {e['views']} photos at "
         f"{e['size'][0]}x{e['size'][1]} with their cameras, preset `{e['preset']}`; one by one (each its own process, "
         f"all cores) **{e['one_by_one_seconds']:.0f} s**, `python -m pipeline batch` on a local two-worker Ray cluster "
         f"**{e['ray_two_workers_seconds']:.0f} s** wall (statuses: {', '.join(e['ray_status'])}).", "",
         "| folder | faces | same faces | largest vertex gap (of the diagonal) | same file bytes |", "|---|---:|---|---:|---|"]
    for name, m in e["meshes"].items():
        gap = "-" if m["max_vertex_gap_rel"] is None else f"{m['max_vertex_gap_rel']:.1e}"
        L.append(f"| {name} | {m['faces']} | {'yes' if m['same_faces'] else 'no'} | {gap} | {'yes' if m['same_bytes'] else 'no'} |")
    return L + [""]


def depth_prior_table(path: Path | None = None) -> list[str]:
    """The depth prior nerf-ds supervises with, against the reference clouds, and the field trained
    without and with each of its sources (bench/depth_prior.json, `python -m bench.depth_prior_error`)."""
    e = _bench_json(path, "depth_prior.json")
    if e is None or "captures" not in e:
        return []
    L = ["## The depth prior against the reference clouds (robovision suite)", "",
         f"`python -m bench.depth_prior_error` ({e.get('measured')}; {e.get('config')}): every supervised ray of the "
         "rays stage's depth prior carried to its point and measured against the capture's reference cloud, "
         "in % of the reference's diagonal.", "",
         "| capture | source | rays | median % | 90th pct % | within 1 % | beyond 5 % |", "|---|---|---:|---:|---:|---:|---:|"]
    for name, r in e["captures"].items():
        for src in ("photo-consistent", "sfm"):
            x = r.get(src, {})
            if not x.get("rays"):
                continue
            L.append(f"| {name[3:]} | {src} | {x['rays']} | {x['median_pct']:.2f} | {x['p90_pct']:.2f} | "
                     f"{100 * x['within_1pct']:.1f} % | {100 * x['beyond_5pct']:.1f} % |")
    for name, t in e.get("train", {}).items():
        L += ["", f"`python -m bench.depth_prior_error --train {name} {t['steps']}` ({t['measured']}): the suite's "
              f"nerf row on a {t['steps']}-step schedule (the same steps for each), without a prior and with each source.", "",
              "| prior | steps | train s | held-out PSNR dB | train PSNR dB | Chamfer % diag | F@1% |", "|---|---:|---:|---:|---:|---:|---:|"]
        for variant, x in t["rows"].items():
            L.append(f"| {variant} | {x['steps']} | {_f(x['train_seconds'], '{:.1f}')} | {_f(x['psnr_heldout_db'])} | "
                     f"{_f(x['psnr_train_db'])} | {x['chamfer_pct']:.2f} | {x['fscore']:.3f} |")
    return L + [""]


def masks_table(path: Path | None = None, dtu_path: Path | None = None) -> list[str]:
    """The automatic masks against the reference clouds' outlines (bench/masks.json, `python -m
    bench.masks_iou`) and DTU scan65 with, without and with automatic masks (bench/dtu_masks.json,
    `python -m bench.dtu_masks`)."""
    e, d = _bench_json(path, "masks.json"), _bench_json(dtu_path, "dtu_masks.json")
    if e is None and d is None:
        return []
    L = ["## Automatic object masks (`rays.mask_source=auto`)", ""]
    if e is not None:
        rows = e["captures"]
        L += [f"`python -m bench.masks_iou` ({e['measured']}, {e['config']}): each photo's mask against the reference "
              "cloud's outline in it, on real pixels. The references are partial bands of the objects, so the IoU is "
              "capped and the share of the outline covered is the figure a bad mask loses "
              "(docs/notes/2026-12-24-automatic-masks-and-the-fields-levers.md; montages in bench/plots/masks_*.jpg).", "",
              "| capture | IoU median | IoU worst | reference covered (median) | photo share masked | dropped | seconds |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        for name, r in rows.items():
            L.append(f"| {name[3:]} | {r['iou_median']:.3f} | {r['iou_min']:.3f} | "
                     f"{r.get('reference_covered_median', 0):.3f} | {r.get('object_fraction_median', 0):.3f} | "
                     f"{r.get('dropped')} | {r.get('mask_seconds')} |")
        L.append(f"| **median** | {_median([r['iou_median'] for r in rows.values()]):.3f} | "
                 f"{min(r['iou_min'] for r in rows.values()):.3f} | "
                 f"{_median([r.get('reference_covered_median', 0) for r in rows.values()]):.3f} | | | |")
        L.append("")
    if d is not None:
        L += [f"DTU scan65 (`python -m bench.dtu_masks`, {d['measured']}, {d['config']}): held-out PSNR on the pixels "
              "of DTU's masks, with DTU's masks, without masks, with the automatic ones.", "",
              "| run | held-out PSNR dB on the masks' pixels | whole photo | training | steps | mask IoU median / worst | seconds |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        for name, r in d["variants"].items():
            iou = f"{r['mask_iou_median']:.3f} / {r['mask_iou_min']:.3f}" if r.get("mask_iou_median") is not None else "–"
            L.append(f"| {name} | {_f(r.get('psnr_heldout_on_mask_db'))} | {_f(r.get('psnr_heldout_db'))} | "
                     f"{_f(r.get('psnr_train_db'))} | {r.get('nerf_steps')} | {iou} | {_f(r.get('seconds'), '{:.0f}')} |")
        L.append("")
    return L


def texture_table(path: Path | None = None) -> list[str]:
    """The textured copy on finished workspaces (bench/texture.json, `python -m bench.texture_study`)."""
    e = _bench_json(path, "texture.json")
    if e is None or "variants" not in e:
        return []
    L = ["## Texture (the mesh stage's textured copy)", "",
         "`python -m bench.texture_study NAME=WORKSPACE ... --set mesh.texture.KEY=VALUE`: each workspace's exported "
         "mesh textured again by the mesh stage's step. Held-out PSNR (dB) on the held-out photos' pixels the mesh "
         "covers, the atlas judged there baked from the training photos alone. *vertex, same photos*: per-vertex "
         "colour blended from those photos the same way (the fair comparison); *fused vertex*: mesh.ply's colours "
         "(marked * where the fusion saw the held-out photos); *field*: the nerf stage's held-out render on the same "
         "pixels. Seconds: unwrap (xatlas) + bake + judge, on this machine.", ""]
    # the defaults in full; every other variant as one line of medians (the study itself is in docs/notes/)
    default = "view_power 2.0"
    others = []
    for label, rows in e["variants"].items():
        if not rows:
            continue
        if label != default:
            tex = [r["holdout_psnr_textured_db"] for r in rows.values() if r.get("holdout_psnr_textured_db")]
            base = [e["variants"].get(default, {}).get(n, {}).get("holdout_psnr_textured_db") for n in rows]
            base = [b for b in base if b] if not label.startswith("defaults") else []  # other workspaces
            others.append(f"| {label} | {len(rows)} | {_f(_median(tex))} | {_f(_median(base))} | "
                          f"{_f(_median([r['seconds'] for r in rows.values()]), '{:.1f}')} |")
            continue
        L += [f"**{label}** ({min(r['measured'] for r in rows.values())} onwards)", "",
              "| scene | photos px | faces | atlas | unwrap s | bake s | all s | unseen % | textured | vertex, same photos | "
              "fused vertex | field | textured - fused vertex |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, r in rows.items():
            mark = "*" if r.get("fusion_saw_holdout") else ""
            gain = (r["holdout_psnr_textured_db"] - r["holdout_psnr_vertex_db"]
                    if "holdout_psnr_textured_db" in r and "holdout_psnr_vertex_db" in r else None)
            L.append(f"| {name} | {r['photo_size'][0]}x{r['photo_size'][1]} | {r['faces']} | {r['atlas_size']} | "
                     f"{r['unwrap_seconds']:.1f} | {r['bake_seconds']:.1f} | {r['seconds']:.1f} | "
                     f"{100 * r['unseen_face_area_fraction']:.1f} | {_f(r.get('holdout_psnr_textured_db'))} | "
                     f"{_f(r.get('holdout_psnr_vertex_photos_db'))} | {_f(r.get('holdout_psnr_vertex_db'))}{mark} | "
                     f"{_f(r.get('holdout_psnr_field_db'))} | {_f(gain, '{:+.2f}')} |")
        L.append("")
    if others:
        L += ["Other settings on the same workspaces (medians over the scenes each ran on; "
              "docs/notes/2026-12-24-the-textured-copy.md):", "",
              f"| variant | scenes | textured dB | {default} on those scenes, dB | seconds |",
              "|---|---:|---:|---:|---:|", *others, ""]
    return L


def formats_table(path: Path | None = None) -> list[str]:
    """HEIC, RAW and video against the runs they stand for (bench/formats.json, `python -m bench.formats`)."""
    e = _bench_json(path, "formats.json")
    if not e:
        return []
    L = ["## The photos people have: HEIC, RAW, video", "",
         "`python -m bench.formats`: each input against the JPEG/PNG run it stands for, on this machine.", ""]
    if "heic" in e:
        h = e["heic"]
        L += [f"**HEIC** ({h['measured']}): kermit's {h['photos']} JPEGs as HEIC (quality 90, EXIF kept), the sfm stage "
              "on both; rotation between the two runs' cameras after aligning their centres.", "",
              "| input | registered | rotation to the JPEG run, median deg | max deg |", "|---|---:|---:|---:|",
              f"| JPEG (as shot) | {h['registered_jpeg']} | 0 | 0 |",
              f"| HEIC, quality 90 | {h['registered_heic']} | {h['rotation_deg_median']:.3f} | {h['rotation_deg_max']:.3f} |"]
        if "jpeg_q90_rotation_deg_median" in h:
            L.append(f"| JPEG saved again at quality 90 | {h['registered_jpeg']} | {h['jpeg_q90_rotation_deg_median']:.3f} | "
                     f"{h['jpeg_q90_rotation_deg_max']:.3f} |")
        L.append("")
    if "dng" in e:
        d = e["dng"]
        L += [f"**RAW** ({d['measured']}): the built-in sample's photos as Bayer-mosaiced DNGs (RGGB, 12-bit linear), the "
              "whole pipeline (balanced) on both, against the sample's truth mesh.", "",
              "| input | registered | F-score | Chamfer % diag | seconds |", "|---|---:|---:|---:|---:|"]
        for k, name in (("png", "the photos as rendered (JPEG)"), ("dng", "DNG")):
            r = d.get(k, {})
            L.append(f"| {name} | {r.get('registered')} of {r.get('views')} | {_f(r.get('fscore'), '{:.3f}')} | "
                     f"{_f(r.get('chamfer_pct'), '{:.3f}')} | {_f(r.get('seconds'), '{:.0f}')} |")
        L.append("")
    if "video-sample" in e:
        v = e["video-sample"]
        L += [f"**Video of the sample** ({v['measured']}): {v['clip_frames']} frames at 30 fps ({v['clip_seconds']} s) on one "
              f"shaky ring, {v['blurred_frames']} of them motion-blurred in three stretches; the whole pipeline (balanced, "
              "the renderer's masks) on the clip and on the sample's 24 photos.", "",
              "| input | frames or photos used | blurred frames kept | registered | F-score | Chamfer % diag | seconds |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        for k, name in (("photos", "the 24 photos"), ("video", "the clip")):
            r = v.get(k, {})
            L.append(f"| {name} | {r.get('kept_frames', r.get('views'))} | {r.get('blurred_kept', '-')} | "
                     f"{r.get('registered')} | {_f(r.get('fscore'), '{:.3f}')} | {_f(r.get('chamfer_pct'), '{:.3f}')} | "
                     f"{_f(r.get('seconds'), '{:.0f}')} |")
        L.append("")
    if "video-speed" in e:
        v = e["video-speed"]
        L += [f"**Video** ({v['measured']}): a synthetic 1080p H.264 clip at 30 fps (a pan across a texture, x264 "
              "ultrafast), decoding and choosing frames.", "",
              "| clip | frames | kept | seconds | seconds per minute of video | peak memory growth MB |",
              "|---|---:|---:|---:|---:|---:|"]
        for k in ("20s", "60s"):
            if k in v:
                r = v[k]
                L.append(f"| {k} | {r['frames']} | {r['kept']} | {r['seconds']:.1f} | {r['seconds_per_minute']:.1f} | "
                         f"{r['peak_rss_growth_mb']:.0f} |")
        L.append("")
    return L


def write_benchmarks(res: dict, path: Path | None = None, plots_dir: Path | None = None) -> Path:
    import os

    path = Path(path or ROOT / "BENCHMARKS.md")
    plots_dir = Path(plots_dir or (PLOTS if path == ROOT / "BENCHMARKS.md" else path.parent / "plots"))

    m = res.get("machine", {})
    w = res.get("warmup", {})
    L = ["# Benchmarks", "",
         f"Generated by `bench/report.py` from `{outputs(res.get('list'))[0].relative_to(ROOT)}`; "
         "do not edit by hand. Reproduce with "
         f"`{res.get('command', 'make bench')}` (list `{res.get('list')}`; `make bench-quick` runs the short list).", "",
         f"Machine: {m.get('cpu')}, {m.get('cores')} cores, {m.get('memory_gb')} GiB; Python {m.get('python')}, "
         f"torch {m.get('torch')} ({m.get('torch_threads')} threads), device **{m.get('device')}**; {m.get('os')}. "
         f"Run {res.get('started')} → {res.get('finished')}.", "",
         f"Warm-up, measured apart and charged to no job: imports {w.get('imports_s')} s, first torch kernels "
         f"{w.get('first_kernels_s')} s.", "",
         "How to read: every job is one scene, one method, one preset and one NeRF time budget, run once in this "
         "fresh process (single runs for the NeRF methods: a median of repeats would multiply the sweep's hours; the "
         "cheap stereo path is the median of 3 runs; stage times of cached sfm/rays are their compute time). `nerf s` is training time; `to mesh` is nerf + depth + fuse + mesh. PSNR/SSIM are "
         "on held-out views the method never trained on. Chamfer and F-score (at 1 % of the reference's diagonal) "
         "are against the ground-truth mesh (synthetic) or reference cloud (robovision), after mapping the exported "
         "mesh back through its stored transform; cameras were the true ones except for `ours-sfm`. The reference "
         "cloud covers the object alone, so there accuracy counts only the mesh inside its box grown by 5 % of its "
         "diagonal (as DTU's observation mask and the Tanks and Temples crop do); the share of the mesh left out is "
         "listed under the table. Depth error is "
         "the median |rendered − true| ray distance on confident pixels, relative to the box diagonal.", ""]
    scenes = []
    for r in res.get("runs", []):
        if r.get("list") == res.get("list") and r["scene"] not in scenes:
            scenes.append(r["scene"])

    order = list(SCENES)
    scenes.sort(key=lambda n: order.index(n) if n in order else len(order))
    L += suite_tables(res)
    L += engine_table()
    L += loaded_table()
    L += cad_table()
    L += scale_table()
    L += batch_table()
    L += depth_prior_table()
    L += texture_table()
    L += masks_table()
    L += formats_table()
    for scene in scenes:
        if scene.startswith("rv-"):
            continue  # in the suite's tables
        rows = _rows(res, scene)
        L += [f"## {scene}", "", f"Regenerate: `python -m bench.run --list {res.get('list')} --only {scene}`.", "",
              SCENES[scene].description if scene in SCENES else "", ""]
        L += ["| method | budget s | sfm s | rays s | nerf s | depth s | fuse s | mesh s | to mesh s | peak MB | "
              "params M | PSNR dB | SSIM | depth err % | Chamfer % diag | F@1% | watertight |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in rows:
            if r.get("status") != "ok":
                L.append(f"| {_label(r)} | {r['budget_s']} | failed: {_short_error(r.get('error', ''))} |" + " |" * 14)
                continue
            s = r.get("stage_seconds", {})
            L.append("| " + " | ".join([
                _label(r), str(r["budget_s"] or "–"), _f(s.get("sfm"), "{:.1f}"), _f(s.get("rays"), "{:.1f}"),
                _f(r.get("nerf_train_seconds") or s.get("nerf"), "{:.1f}"), _f(s.get("depth"), "{:.1f}"),
                _f(s.get("fuse"), "{:.1f}"), _f(s.get("mesh"), "{:.1f}"), _f(r.get("seconds_to_mesh_after_rays"), "{:.1f}"),
                _f(r.get("peak_rss_mb"), "{:.0f}"),
                _f(r["nerf_params"] / 1e6 if r.get("nerf_params") else None, "{:.2f}"),
                _f(r.get("psnr_heldout_db")), _f(r.get("ssim_heldout"), "{:.3f}"),
                _f(100 * r["depth_error_median_rel"] if r.get("depth_error_median_rel") is not None else None, "{:.2f}"),
                _f(100 * r["chamfer_rel_diagonal"] if r.get("chamfer_rel_diagonal") is not None else None, "{:.2f}"),
                _f(r.get("fscore"), "{:.3f}"), {True: "yes", False: "no"}.get(r.get("watertight"), "–")]) + " |")
        L += [_measured_when(rows)]
        cropped = [r for r in rows if r.get("status") == "ok" and r.get("mesh_outside_crop_fraction") is not None]
        if cropped:
            L.append("\nMesh outside the reference's box (not counted for accuracy): " + ", ".join(
                f"{_label(r)} {r['budget_s'] or ''} {100 * r['mesh_outside_crop_fraction']:.0f} %".replace("  ", " ")
                for r in cropped) + ".")
        extra = [r for r in rows if r.get("pose_rotation_error_deg_median") is not None]
        for r in extra:
            L.append(f"\nPose error of `ours-sfm` against the true cameras (Sim(3)-aligned): median rotation "
                     f"{r['pose_rotation_error_deg_median']:.3f}°, median centre "
                     f"{100 * r['pose_centre_error_rel_median']:.3f} % of the camera extent.")
        ratios = _ratios(rows)
        if ratios:
            L += ["", "Ratios within this run (ours, balanced, at the nearest budget, over the baseline; time × < 1 "
                  "means ours is faster, Chamfer × < 1 more accurate):", ""] + ratios
        notes = sorted({r["note"] for r in rows if r.get("note")})
        if notes:
            L += [""] + [f"Note: {n}" for n in notes]
        for p in plot_scene(res, scene, plots_dir):
            L += ["", f"![{p.stem}]({os.path.relpath(p, path.parent)})"]
        L.append("")

    done = {(r["scene"], r["method"], r["preset"], r["budget_s"]) for r in res.get("runs", [])
            if r.get("list") == res.get("list")}
    missing = [j for j in LISTS.get(res.get("list"), [])
               if (j["scene"], j["method"], j["preset"], j["budget_s"]) not in done]
    if missing:
        L += ["## Not measured in this run", "",
              "These jobs of the list did not run (the run was stopped before them); rerun the same command to "
              "add them (finished jobs are kept):", ""]
        L += [f"- {j['scene']} {j['method']} ({j['preset']}) {j['budget_s']} s" for j in missing] + [""]
    L += ["## Studies", "", "What each figure above led to, and the side-by-side runs behind the defaults, are in "
          f"[docs/notes/]({os.path.relpath(ROOT / 'docs' / 'notes' / 'README.md', path.parent)}) (one dated file per "
          f"study) and [docs/decisions.md]({os.path.relpath(ROOT / 'docs' / 'decisions.md', path.parent)}).", ""]
    path.write_text("\n".join(L) + "\n")
    return path
