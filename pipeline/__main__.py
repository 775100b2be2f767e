"""Command line: ``python -m pipeline reconstruct|synth ...``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cache import LockError
from .config import ConfigError, load_config
from .runner import STAGE_ORDER, PipelineError, RunInputs, reconstruct

SAMPLE_SCENE = "turntable"


def photo_inputs(photos: Path) -> tuple[Path, Path | None]:
    """A folder of photos, or a folder holding ``images/`` (and optionally ``masks/``); for
    ``scan/images`` a sibling ``scan/masks`` is found too."""
    image_dir = photos / "images" if (photos / "images").is_dir() else photos
    cands = [photos / "masks", image_dir / "masks"]
    if image_dir.name.lower() == "images":
        cands.append(image_dir.parent / "masks")
    for cand in cands:
        if cand.is_dir():
            return image_dir, cand
    return image_dir, None


def cmd_reconstruct(args) -> int:
    cfg = load_config(args.preset, args.config or [], args.set or [])
    truth = Path(args.truth) if args.truth else None
    if args.photos is None:
        from .synth import SynthOptions, render_scene

        out = Path(args.out or f"runs/sample")
        photos = out / "photos"
        if not (photos / "transforms.json").exists():
            print(f"rendering the built-in sample scene into {photos}")
            render_scene(SAMPLE_SCENE, photos, SynthOptions())
        truth = truth or photos / "transforms.json"
    else:
        photos = Path(args.photos)
        resolved = photos.resolve()
        # "scan/images" is named after "scan", not after "images"
        name = resolved.parent.name if resolved.name.lower() == "images" else resolved.name
        out = Path(args.out or Path("runs") / name)
    image_dir, mask_dir = photo_inputs(photos)
    run = RunInputs(image_dir=image_dir, mask_dir=mask_dir, poses=Path(args.poses) if args.poses else None,
                    truth=truth, holdout=Path(args.holdout) if args.holdout else None)
    report = reconstruct(run, out, cfg, force=tuple(args.force or ()), from_stage=args.from_stage,
                         until=args.until)
    print(f"report: {out / 'report.json'}")
    return 0 if report["status"] == "ok" else 1


def cmd_synth(args) -> int:
    from .synth import SynthOptions, render_scene

    opts = SynthOptions(views=args.views, width=args.width, height=args.height, seed=args.seed,
                        marker=not args.no_marker, image_format=args.format)
    out = render_scene(args.name, Path(args.out), opts)
    print(f"wrote {out}")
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
    r.add_argument("--force", action="append", choices=STAGE_ORDER, help="recompute this stage (repeatable)")
    r.add_argument("--from", dest="from_stage", choices=STAGE_ORDER, help="recompute from this stage on")
    r.add_argument("--until", choices=STAGE_ORDER, help="stop after this stage")
    r.set_defaults(func=cmd_reconstruct)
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
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except (PipelineError, ConfigError, LockError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished stages are kept; rerun the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
