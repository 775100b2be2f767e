"""What the bench runs: its scenes, its methods (each a list of config overrides), and its job lists.

Data only, read by bench/run.py (which runs the jobs) and bench/report.py (which lays out the tables).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import preset_overrides

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
RESULTS = BENCH / "results.json"
WORK = BENCH / "runs"
QUICK = BENCH / "quick"
"""The quick list's results, page and plots: a development check must never overwrite the committed
BENCHMARKS.md and bench/results.json of the standard list."""


def outputs(list_name: str) -> tuple[Path, Path]:
    """(results.json, BENCHMARKS.md) of one list."""
    if list_name == "quick":
        return QUICK / "results.json", QUICK / "BENCHMARKS.md"
    return RESULTS, ROOT / "BENCHMARKS.md"

@dataclass
class Scene:
    name: str
    kind: str  # synthetic | strecha | middlebury | robovision | nerf_synthetic | dtu
    folder: str = ""
    overrides: list = field(default_factory=list)
    description: str = ""


SCENES = {
    "synthetic": Scene("synthetic", "synthetic", description="built-in turntable (frame with a hole, 120x90x45 mm), "
                       "32 views 200x200, true metric poses, ground-truth mesh"),
    "synthetic-quick": Scene("synthetic-quick", "synthetic", description="the same at 20 views 120x120"),
    "sample": Scene("sample", "synthetic", overrides=["mesh.marker_size_mm=50"],
                    description="the `make reconstruct` sample as it runs it: the same turntable, 24 views 400x300, poses from "
                    "SfM, scale from its two 50 mm ArUco markers, the balanced preset's own schedule (its "
                    "nerf.max_steps, stopped early when the held-out PSNR converges), ground-truth mesh"),
    "fountain": Scene("fountain", "strecha", "strecha_fountain-P11_x4", ["rays.downscale=2"],
                      "EPFL fountain-P11, 11 photos 768x512 (used at 384x256), ground-truth cameras"),
    "fountain-full": Scene("fountain-full", "strecha", "strecha_fountain-P11_full", [],
                           "EPFL fountain-P11 at full size: 11 photos 3072x2048 (6.3 MP; the balanced preset works them at 1600x1067, its "
                           "sfm.max_image_side), ground-truth cameras"),
    "temple": Scene("temple", "middlebury", "middlebury_templeRing_subset", [],
                    "Middlebury templeRing subset, 19 photos 640x480, ground-truth cameras"),
    "robovision": Scene("robovision", "robovision", "robovision_mvs_2016_10_25__12_12_50",
                        ["rays.downscale=4", "nerf.max_resolution=128"],
                        "Robovision MVS object, 12 photos 1280x1024 (used at 320x256), calibrated cameras, "
                        "PMVS reference cloud (metres)"),
}
SCENES["chair"] = Scene("chair", "nerf_synthetic", "nerf_synthetic_chair_subset", [],
                        "NeRF-synthetic chair: 25 training views 200x200 with true poses, their alpha as soft masks (targets composited "
                        "on white), its 13 held-out views; PSNR only (field and held-out evaluation, no mesh)")
SCENES["dtu65"] = Scene("dtu65", "dtu", "dtu_scan65_neus_x4", [],
                        "DTU scan65 (a skull: real photos, fine relief), 49 photos 400x300 with object masks and the "
                        "robot's true cameras; every 8th photo held out (7 of 49), composited on white; no reference "
                        "geometry here, so PSNR only")
ROBOVISION_SUITE = ["robovision_mvs_2016_10_24__17_43_02", "robovision_mvs_2016_10_24__17_44_51",
                    "robovision_mvs_2016_10_24__18_25_52", "robovision_mvs_2016_10_24__18_26_46",
                    "robovision_mvs_2016_10_24__18_27_23", "robovision_mvs_2016_10_25__12_11_32",
                    "robovision_mvs_2016_10_25__12_12_50", "robovision_mvs_2016_10_25__12_57_06"]
"""Eight real objects (five walnuts, three textured objects) on one calibrated 12-camera ring: one suite,
judged by its median, never a capture at a time."""
for _folder in ROBOVISION_SUITE:
    SCENES["rv-" + _folder.split("mvs_")[1]] = Scene(
        "rv-" + _folder.split("mvs_")[1], "robovision", _folder, [],
        "Robovision MVS capture, 12 photos 1280x1024 at full size, calibrated cameras, PMVS reference cloud (m)")
SUITE_SCENES = [n for n in SCENES if n.startswith("rv-")]

def method(name: str) -> list[str]:
    """A bench method's config overrides, from configs/bench/<name>.yaml."""
    return preset_overrides(f"bench/{name}")


FIXED_CAPACITY = method("fixed")
NERF_ON_SUITE = method("nerf-on-suite")
TV_FOR_PSNR = method("tv")
TV_DIST_FOR_PSNR = method("tv-dist")
TV_DIST_PX4_FOR_PSNR = method("tv-dist-px4")
OUTSIDE_FIELD = method("outside")
METHODS = {"ours": [], "ours-sfm": [], "fixed": FIXED_CAPACITY, "ours-tv": TV_FOR_PSNR,
           "ours-tv-dist": TV_DIST_FOR_PSNR, "ours-tv-dist-px4": TV_DIST_PX4_FOR_PSNR,
           "outside": OUTSIDE_FIELD, "vanilla": method("vanilla")}
"""The pipeline methods' overrides on every scene but the suite's (whose rows are SUITE_METHODS)."""
SUITE_METHODS = {
    "ours": [],
    "field": method("field-on-suite"),
    "field-fill4": method("field-on-suite") + method("fill-4"),
    "mvs-320": method("mvs-on-suite"),
    "nerf": NERF_ON_SUITE,
    "nerf-ds": NERF_ON_SUITE + method("depth-prior"),
    "fixed": NERF_ON_SUITE + FIXED_CAPACITY,
    # issue 37's ablation, at the field row's size and steps: the field alone, then one lever at a time
    "abl37-field": method("field-on-suite") + method("abl37-field"),
    "abl37-masks": method("field-on-suite") + method("abl37-field") + method("abl37-masks"),
    "abl37-seed": method("field-on-suite") + method("abl37-field") + method("abl37-seed"),
    "abl37-prior": method("field-on-suite") + method("abl37-field") + method("abl37-seed") + method("abl37-prior"),
    "abl37-judged": method("field-on-suite") + method("abl37-field") + method("abl37-seed") + method("abl37-prior")
    + method("abl37-judged"),
    "abl37-sdf": method("field-on-suite") + method("abl37-field") + method("abl37-seed") + method("abl37-prior")
    + method("abl37-sdf"),
    "field-masks": method("field-on-suite") + method("abl37-all-masks"),
    # the regulariser ablation: the nerf row again, side by side in one run, then with each regulariser
    "abl-none": NERF_ON_SUITE,
    "abl-tv": NERF_ON_SUITE + method("abl-tv"),
    "abl-distortion": NERF_ON_SUITE + method("abl-distortion"),
}
"""Rows of the suite table. `ours`: the defaults at full size (since issue 37 a field on every capture;
its rows before that are the plane sweep alone); `field`: the same defaults at 320x256 on 500 steps;
`field-fill4`: the same with the field filling the mvs maps' small holes;
`mvs-320`: the mvs stage's depths alone at that size; the nerf rows are the field as it was before the
mvs stage fed it (nerf-ds: with the sparse and photo-consistent points as depth supervision; fixed: the
field at a fixed 192^3)."""
ABLATION_SCENES = ["rv-2016_10_24__17_43_02", "rv-2016_10_24__18_26_46", "rv-2016_10_25__12_12_50",
                   "rv-2016_10_25__12_57_06"]
"""Four of the eight (two walnuts, the worst granule capture, one textured object): three field runs
each cost ~3 min, so the ablation is judged on these four, side by side."""


def J(scene, method, budget, preset="balanced"):
    return {"scene": scene, "method": method, "budget_s": budget, "preset": preset}


LISTS = {
    "quick": [J("synthetic-quick", "ours", 10), J("synthetic-quick", "ours", 30),
              J("synthetic-quick", "fixed", 30), J("synthetic-quick", "vanilla", 30),
              J("synthetic-quick", "sgbm", 0)],
    "standard": [
        J("sample", "ours-sfm", 0),
        J("chair", "ours", 30), J("chair", "ours", 120), J("chair", "ours", 0),
        J("chair", "ours-tv", 0), J("chair", "ours-tv", 120), J("chair", "ours-tv", 600),
        J("chair", "ours-tv-dist", 0), J("chair", "ours-tv-dist-px4", 0),
        J("dtu65", "ours", 0), J("dtu65", "ours", 120), J("dtu65", "ours-tv", 0),
        J("synthetic", "ours", 15), J("synthetic", "ours", 30), J("synthetic", "ours", 60), J("synthetic", "ours", 120),
        J("synthetic", "ours", 60, "fast"), J("synthetic", "ours-sfm", 60),
        J("synthetic", "fixed", 15), J("synthetic", "fixed", 60),
        J("synthetic", "vanilla", 60), J("synthetic", "sgbm", 0), J("synthetic", "nerfacto", 60),
        J("fountain", "ours", 0), J("fountain", "sgbm", 0), J("fountain", "fixed", 30),
        J("fountain", "outside", 120),
        J("fountain-full", "ours", 0), J("fountain-full", "outside", 120),
        J("robovision", "ours", 30), J("robovision", "sgbm", 0), J("robovision", "ours", 120),
        J("robovision", "fixed", 30),
        J("fountain", "vanilla", 60), J("robovision", "vanilla", 60),
        J("fountain", "nerfacto", 60), J("robovision", "nerfacto", 60),
    ],
}
SUITE_JOBS = ([J(s, "ours", 0) for s in SUITE_SCENES] + [J(s, "sgbm", 0) for s in SUITE_SCENES]
                       + [J(s, "mvs-320", 0) for s in SUITE_SCENES] + [J(s, "field", 0) for s in SUITE_SCENES]
                       + [J(s, "field-fill4", 0) for s in SUITE_SCENES]
                       + [J(s, "nerf", 60) for s in SUITE_SCENES] + [J(s, "nerf-ds", 60) for s in SUITE_SCENES]
                       + [J(s, "fixed", 60) for s in SUITE_SCENES]
                       + [J(s, m, 60) for s in ABLATION_SCENES for m in ("abl-none", "abl-tv", "abl-distortion")]
                       + [J(s, m, 0) for m in ("abl37-field", "abl37-masks", "abl37-seed", "abl37-prior", "abl37-judged",
                                                 "abl37-sdf", "field-masks")
                          for s in SUITE_SCENES])
"""Cheapest rows first, so a cut-short run still fills the suite's main columns."""
LISTS["standard"] = LISTS["standard"] + SUITE_JOBS
LISTS["full"] = LISTS["standard"] + [
    J(s, m, b, p) for s in ("synthetic", "fountain", "temple", "robovision") for m in ("ours", "fixed")
    for b in (15, 30, 60, 120, 300) for p in ("fast", "balanced", "quality")]
