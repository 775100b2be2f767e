"""Where the sample's flat faces lose their place: the fusion, or the depth maps it fuses. The workspace's
own fuse settings and cameras are used three ways, each fused with stages.fuse.tsdf.fuse_depth_maps and
measured by bench/planarity.py against the truth:

  truth    the true surface's depth, ray cast in the workspace's own cameras (the truth mapped into the
           SfM frame by the Sim(3) of the camera centres), on the pixels the depth stage kept
  own      the depth stage's maps, as the fuse stage fuses them
  own-jumps the same without the pixels next to a depth jump of more than --max-jump-px footprints

    python bench/fusion_bias.py WORKSPACE [--max-jump-px 3]

The meshes go to WORKSPACE/fusion_bias/ (SfM frame); the planarity lines are printed per case.
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
from vision.cameras import load_transforms_json
from vision.geometry import apply_transform, umeyama_sim3
from stages.fuse.tsdf import fuse_depth_maps


def depth_jumps(z: np.ndarray, focal_px: float, max_jump_px: float) -> np.ndarray:
    """Valid depths that differ from a valid 4-neighbour's by more than max_jump_px footprints (z / f)."""
    valid = z > 0
    jump = np.zeros(z.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        a, b = tuple(a), tuple(b)
        big = valid[a] & valid[b] & (np.abs(z[a] - z[b]) > max_jump_px * np.maximum(z[a], z[b]) / focal_px)
        jump[a] |= big
        jump[b] |= big
    return jump


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--max-jump-px", type=float, default=3.0)
    args = ap.parse_args()
    ws = args.workspace
    out = ws / "fusion_bias"
    out.mkdir(exist_ok=True)
    cams = {c["name"]: c for c in json.loads((ws / "rays" / "cameras.json").read_text())}
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    world_from_norm = np.asarray(scene["world_from_norm"], np.float64)
    fuse_cfg = json.loads((ws / "fuse" / "fuse.json").read_text())
    truth_cams = {Path(f.name).name: f.c2w[:3, 3] for f in load_transforms_json(ws / "photos" / "transforms.json")}
    common = sorted(set(cams) & set(truth_cams))
    s, R, t = umeyama_sim3(np.stack([np.asarray(cams[n]["c2w_world"])[:3, 3] for n in common]),
                           np.stack([truth_cams[n] for n in common]))
    truth = o3d.io.read_triangle_mesh(str(ws / "photos" / "ground_truth.ply"))
    tv_norm = apply_transform(np.linalg.inv(world_from_norm), ((np.asarray(truth.vertices) - t) @ R) / s)
    caster = o3d.t.geometry.RaycastingScene()
    caster.add_triangles(o3d.core.Tensor(tv_norm.astype(np.float32)),
                         o3d.core.Tensor(np.asarray(truth.triangles).astype(np.uint32)))
    cases = {"truth": [], "own": [], "own-jumps": []}
    dropped = kept = 0
    for r in json.loads((ws / "depth" / "views.json").read_text())["views"]:
        c = cams[r["name"]]
        K = np.asarray(r.get("K", c["K"]), np.float64)
        with np.load(ws / "depth" / f"{r['name']}.npz") as z:
            own, rgb = z["z_depth"].astype(np.float32), z["rgb"]
        H, W = own.shape
        c2w = np.asarray(c["c2w"], np.float64)
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3], dirs.shape), dirs], -1).reshape(-1, 6)
        hit = caster.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy().reshape(H, W)
        true_z = np.where(np.isfinite(hit) & (own > 0), hit, 0.0).astype(np.float32)  # z, as dirs have z = 1
        jumps = depth_jumps(own, float(np.sqrt(K[0, 0] * K[1, 1])), args.max_jump_px)
        dropped, kept = dropped + int(jumps.sum()), kept + int((own > 0).sum())
        view = {"name": r["name"], "rgb": rgb, "K": K, "c2w": c2w, "depth_max": c["near_far"][1] * 1.01}
        cases["truth"].append(dict(view, z_depth=true_z))
        cases["own"].append(dict(view, z_depth=own))
        cases["own-jumps"].append(dict(view, z_depth=np.where(jumps, 0.0, own).astype(np.float32)))
    print(f"depth pixels next to a jump of more than {args.max_jump_px:g} footprints: {dropped / max(kept, 1):.1%}")
    for name, views in cases.items():
        vn, f, _, _ = fuse_depth_maps(views, fuse_cfg["voxel_size_norm"], fuse_cfg["truncation_voxels"],
                                      fuse_cfg["weight_threshold"], box=np.asarray(scene["aabb_norm"]))
        path = out / f"{name}.ply"
        o3d.io.write_triangle_mesh(str(path), o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(apply_transform(world_from_norm, vn)), o3d.utility.Vector3iVector(f)))
        res = subprocess.run([sys.executable, str(ROOT / "bench" / "planarity.py"), str(ws),
                              str(ws / "photos" / "transforms.json"), str(ws / "photos" / "ground_truth.ply"), str(path)],
                             capture_output=True, text=True, check=True)
        print(f"--- {name}\n{res.stdout.strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
