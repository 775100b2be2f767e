"""Command line: ``python -m pipeline reconstruct|batch|synth ...``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cache import LockError
from .config import RENAMED, ConfigError, load_config, preset_overrides
from .inputs import parse_pixel_point, photo_inputs
from .runner import STAGE_ORDER, PipelineError, RunInputs, reconstruct

def cad_sets(sets: list[str]) -> list[str]:
    """The user's ``--set`` overrides, then configs/cad.yaml's for every key the user did not set."""
    given = {RENAMED.get(k, k) for k in (x.split("=", 1)[0].strip() for x in sets)}
    return list(sets) + [s for s in preset_overrides("cad") if s.split("=", 1)[0] not in given]

SAMPLE_SCENE = "turntable"


def cmd_reconstruct(args) -> int:
    sets = list(args.set or [])
    if args.cad:
        sets = cad_sets(sets)
    if args.marker_size_mm:
        sets.append(f"mesh.marker_size_mm={args.marker_size_mm}")
    if args.known_distance:
        a, b, mm = args.known_distance
        sets += [f"mesh.known_distance_ids=[{int(a)}, {int(b)}]", f"mesh.known_distance_mm={mm}"]
    if args.known_distance_px:
        import json as _json

        a, b, mm = args.known_distance_px
        sets += [f"mesh.known_distance_points={_json.dumps([parse_pixel_point(a), parse_pixel_point(b)])}",
                 f"mesh.known_distance_mm={mm}"]
    truth = Path(args.truth) if args.truth else None
    truth_mesh = Path(args.truth_mesh) if args.truth_mesh else None
    if args.photos is None:
        from scenes.synth import SynthOptions, render_scene

        out = Path(args.out or f"runs/sample")
        photos = out / "photos"
        if not (photos / "transforms.json").exists():
            print(f"rendering the built-in sample scene into {photos}")
            render_scene(SAMPLE_SCENE, photos, SynthOptions())
        truth = truth or photos / "transforms.json"
        truth_mesh = truth_mesh or photos / "ground_truth.ply"
        if not args.marker_size_mm and not any(x.startswith("mesh.marker_size_mm") for x in sets):
            sets.append(f"mesh.marker_size_mm={SynthOptions().marker_size_m * 1000:g}")  # the sample carries ArUco markers
    else:
        photos = Path(args.photos)
        resolved = photos.resolve()
        # "scan/images" is named after "scan", not after "images"
        name = (resolved.stem if resolved.is_file() else  # a video: runs/clip, not runs/clip.mp4
                resolved.parent.name if resolved.name.lower() == "images" else resolved.name)
        out = Path(args.out or Path("runs") / name)
    cfg = load_config(args.preset, args.config or [], sets)
    image_dir, mask_dir = photo_inputs(photos)
    run = RunInputs(truth_mesh=truth_mesh, image_dir=image_dir, mask_dir=mask_dir, poses=Path(args.poses) if args.poses else None,
                    truth=truth, holdout=Path(args.holdout) if args.holdout else None)
    report = reconstruct(run, out, cfg, force=tuple(args.force or ()), from_stage=args.from_stage,
                         until=args.until)
    print(f"report: {out / 'report.json'}")
    return 0 if report["status"] == "ok" else 1


def cmd_batch(args) -> int:
    from .batch import run_batch

    sets = list(args.set or [])
    if args.cad:
        sets = cad_sets(sets)
    res = run_batch([Path(f) for f in args.folders], Path(args.out), args.preset, sets, use_ray=not args.no_ray,
                    address=args.ray_address, workers=args.workers)
    failed = [r for r in res["folders"] if r.get("status") != "ok"]
    for r in failed:
        print(f"failed: {r['folder']}: {r.get('error', r.get('status'))}")
    print(f"batch: {len(res['folders']) - len(failed)} of {len(res['folders'])} folders ok; {Path(args.out) / 'batch.json'}")
    return 0 if not failed else 1


def cmd_synth(args) -> int:
    from scenes.synth import SynthOptions, render_scene

    opts = SynthOptions(views=args.views, width=args.width, height=args.height, seed=args.seed,
                        marker=not args.no_marker, image_format=args.format)
    out = render_scene(args.name, Path(args.out), opts)
    print(f"wrote {out}")
    return 0


def cmd_evaluate_mesh(args) -> int:
    import json

    import numpy as np

    from .evaluate import icp_refine, load_geometry, mesh_errors, sample_surface

    v, f = load_geometry(Path(args.mesh))
    if f is None:
        raise ValueError(f"{args.mesh} has no triangles: give a mesh to evaluate")
    ref_v, ref_f = load_geometry(Path(args.reference))
    if args.transform:
        T = np.loadtxt(args.transform).reshape(4, 4)
        v = v @ T[:3, :3].T + T[:3, 3]
    out = {}
    if args.icp:
        diag = float(np.linalg.norm(ref_v.max(0) - ref_v.min(0)))
        ref_pts = sample_surface(ref_v, ref_f, 100_000) if ref_f is not None else ref_v
        T = icp_refine(sample_surface(v, f, 100_000), ref_pts, args.icp_distance or 0.05 * diag)
        v = v @ T[:3, :3].T + T[:3, 3]
        out["icp_transform"] = T.tolist()
    out.update(mesh_errors(v, f, ref_v, ref_f, args.threshold, crop_margin=args.crop_margin))
    print(json.dumps(out, indent=1))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reconstruct", help="photos -> mesh, every stage cached in OUT")
    r.add_argument("photos", nargs="?", help="photo folder (default: render the built-in sample scene)")
    r.add_argument("--out", help="workspace folder (default: runs/<photo folder name>)")
    r.add_argument("--preset", default="balanced", help="fast | balanced | quality | tiny, or a YAML path")
    r.add_argument("--config", action="append", help="extra YAML file merged over the preset")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one config value")
    r.add_argument("--poses", help="known cameras: transforms.json or a COLMAP model folder")
    r.add_argument("--holdout", help="text file naming the photos held out from NeRF training, one per line")
    r.add_argument("--truth", help="ground-truth transforms.json, for error figures in the report")
    r.add_argument("--truth-mesh", help="ground-truth mesh or point cloud in the frame of --truth (mesh error)")
    r.add_argument("--marker-size-mm", type=float, help="side of the printed ArUco markers, for metric scale")
    r.add_argument("--known-distance", nargs=3, metavar=("ID_A", "ID_B", "MM"),
                   help="distance in mm between the centres of two ArUco markers, for metric scale")
    r.add_argument("--known-distance-px", nargs=3, metavar=("POINT_A", "POINT_B", "MM"),
                   help="distance in mm between two points, each given as PHOTO:U,V;PHOTO:U,V (the same point "
                        "in two or more photos), for metric scale")
    r.add_argument("--cad", action="store_true",
                   help="CAD deliverables (configs/cad.yaml): a decimated mesh (mesh/mesh_cad.stl, mesh.target_faces) and "
                        "mesh.step, planar regions snapped flat (mesh.planes.flatten)")
    r.add_argument("--force", action="append", choices=STAGE_ORDER, help="recompute this stage (repeatable)")
    r.add_argument("--from", dest="from_stage", choices=STAGE_ORDER, help="recompute from this stage on")
    r.add_argument("--until", choices=STAGE_ORDER, help="stop after this stage")
    r.set_defaults(func=cmd_reconstruct)
    b = sub.add_parser("batch", help="many photo folders, each into OUT/<folder name>, on Ray when installed")
    b.add_argument("folders", nargs="+", help="photo folders (a transforms.json inside one gives its known cameras)")
    b.add_argument("--out", required=True, help="folder for the workspaces and batch.json")
    b.add_argument("--preset", default="balanced", help="fast | balanced | quality | tiny, or a YAML path")
    b.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one config value")
    b.add_argument("--cad", action="store_true", help="also write the CAD mesh and STEP file for every folder")
    b.add_argument("--no-ray", action="store_true", help="one folder after the other, without Ray")
    b.add_argument("--ray-address", help="a running Ray cluster (default: start a local one)")
    b.add_argument("--workers", type=int, help="CPUs of the local Ray instance (default: all): folders at once")
    b.set_defaults(func=cmd_batch)
    s = sub.add_parser("synth", help="render a synthetic photo set with known geometry")
    s.add_argument("name", help="turntable | thin | textureless | far")
    s.add_argument("--out", required=True)
    s.add_argument("--views", type=int, default=24)
    s.add_argument("--width", type=int, default=400)
    s.add_argument("--height", type=int, default=300)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--format", choices=["jpg", "png"], default="jpg")
    s.add_argument("--no-marker", action="store_true")
    s.set_defaults(func=cmd_synth)
    e = sub.add_parser("evaluate-mesh", help="accuracy, completeness, Chamfer, F-score of a mesh (JSON)")
    e.add_argument("mesh")
    e.add_argument("reference", help="reference mesh or point cloud, same frame and units")
    e.add_argument("--threshold", type=float, help="F-score distance (default 1 %% of the reference diagonal)")
    e.add_argument("--transform", help="text file with a 4x4 matrix applied to the mesh first")
    e.add_argument("--icp", action="store_true", help="refine the alignment with rigid ICP first")
    e.add_argument("--crop-margin", type=float, help="count accuracy only for the mesh inside the reference's box "
                   "grown by this fraction of its diagonal (for a reference of the object alone)")
    e.add_argument("--icp-distance", type=float, help="ICP correspondence distance (default 5 %% of the diagonal)")
    e.set_defaults(func=cmd_evaluate_mesh)
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except (PipelineError, ConfigError, LockError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished stages are kept; rerun the same command to continue", file=sys.stderr)
        return 130
    except OSError as e:  # disk full or unwritable --out outside a stage: no traceback, say what to do
        print(f"error: {e.strerror or e} ({e.filename or 'the workspace'}); finished stages are kept: fix "
              "this (free space, permissions) and rerun the same command", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
