"""The textured copy on finished workspaces (issue 38): atlas, seconds, and held-out PSNR of the
textured mesh beside the vertex colours and the field, per view-weight power.

    python -m bench.texture_study NAME=WORKSPACE ... [--set mesh.texture.KEY=VALUE ...] [--label L]

Each workspace's exported mesh (mesh/mesh.ply, mesh.json's output_from_world) is textured again by
stages/mesh/texture.py into a scratch folder, with the mesh stage's own step and config; the figures go
into bench/texture.json under the label (default: the config's non-default keys, or "defaults"), one row
a scene. The held-out figures are those of the step: the atlas baked from the training views alone, on
the held-out photos' pixels the mesh covers.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.registry import BENCH

OUT = BENCH / "texture.json"


def texture_workspace(ws: Path, cfg) -> dict:
    import open3d as o3d

    from stages.mesh.export import UNIT_PER_METRE, units_note
    from stages.mesh.texture import textured_export
    from stages.rays.split import read_split
    from vision.geometry import apply_transform

    mesh_json = json.loads((ws / "mesh" / "mesh.json").read_text())
    output_from_world = np.asarray(mesh_json["output_from_world"], np.float64)
    m = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh.ply"))
    v_out, f = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
    colours = np.asarray(m.vertex_colors, np.float64)
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    _, held = read_split(ws / "rays")
    units = mesh_json["units"]
    fused = json.loads((ws / "fuse" / "manifest.json").read_text()).get("figures", {})
    with tempfile.TemporaryDirectory() as tmp:
        fig = textured_export(Path(tmp), apply_transform(np.linalg.inv(output_from_world), v_out), v_out, f, colours,
                              cams, ws / "rays", held, ws / "nerf" / "holdout", cfg,
                              1.0 / UNIT_PER_METRE[units] if units in UNIT_PER_METRE else 1.0, units_note(units))
    fig.pop("files", None)
    fig["faces"] = int(len(f))
    fig["photo_size"] = [cams[0]["width"], cams[0]["height"]]
    # the fusion's vertex colours saw the held-out photos when every view was fused (depth.include_holdout)
    fig["fusion_saw_holdout"] = bool(held) and fused.get("views_used") == len(cams)
    return fig


def main(argv=None) -> None:
    from pipeline.config import load_config

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspaces", nargs="+", help="NAME=WORKSPACE")
    ap.add_argument("--set", action="append", default=[], help="mesh.texture.KEY=VALUE")
    ap.add_argument("--label", default=None)
    a = ap.parse_args(argv)
    cfg = load_config("balanced", overrides=a.set).mesh.texture
    label = a.label or (", ".join(s.split("texture.", 1)[-1] for s in a.set) or "defaults")
    data = json.loads(OUT.read_text()) if OUT.exists() else {}
    rows = data.setdefault("variants", {}).setdefault(label, {})
    for item in a.workspaces:
        name, ws = item.split("=", 1)
        fig = texture_workspace(Path(ws), cfg)
        fig["measured"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        rows[name] = fig
        print(name, {k: fig.get(k) for k in ("faces", "atlas_size", "seconds", "holdout_psnr_textured_db",
                                             "holdout_psnr_vertex_photos_db", "holdout_psnr_vertex_db",
                                             "holdout_psnr_field_db")}, flush=True)
        OUT.write_text(json.dumps(data, indent=1))  # after each scene: a long run loses nothing


if __name__ == "__main__":
    main()
