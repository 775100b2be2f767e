"""Synthetic photo sets with known geometry, rendered by ray casting with open3d (CPU).

Each scene writes ``images/*.jpg`` (or .png), ``masks/*.png`` (object alpha), ``transforms.json``
(ground-truth cameras, nerfstudio convention, metres), ``ground_truth.ply`` (the object mesh, metres)
and ``scene.json`` (what was rendered, marker corners, bounds). Deterministic for a given seed.

Textures are solid (3-D) value noise evaluated at the hit point, so every surface has blob and corner
structure for SIFT at every scale the cameras see, and no UV unwrapping is needed.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, asdict
from pathlib import Path

import numpy as np

from vision.cameras import Frame, write_transforms_json
from vision.geometry import look_at, pixel_centers

SCENES = ("turntable", "thin", "textureless", "far", "flat")


@dataclass
class SynthOptions:
    views: int = 24
    width: int = 400
    height: int = 300
    fov_deg: float = 50.0
    radius_m: float = 0.42
    elevations_deg: tuple = (22.0, 42.0)
    supersample: int = 2
    specular: float = 0.25
    marker: bool = True
    marker_size_m: float = 0.05
    image_format: str = "jpg"
    jpeg_quality: int = 95
    seed: int = 0
    offset_m: tuple = (0.0, 0.0, 0.0)
    """World translation of the whole scene (the far-from-origin scene uses ~1e5 m)."""
    scale: float = 1.0
    """World units per rendered metre: the photos do not change, the written cameras, mesh and markers
    are scaled (1e-2: a 1.2 mm object; 1e4: a 1.2 km one), to test that nothing depends on units."""
    texture: str = "noise"
    """'noise' (unique everywhere) or 'stripes' (one pattern repeated every 1 cm: hard for matching)."""
    rig: str = "ring"
    """'ring' (cameras around the object) or 'rotation' (all cameras within ``baseline_m`` of one
    point, panning across the object: no depth from motion when the baseline is 0)."""
    baseline_m: float = 0.0
    exposure: float = 1.0
    """Scales the rendered radiance before 8-bit quantisation (0.15: a dark, low-contrast capture)."""
    ground_palette: str = "own"
    """'own' (blue-grey, unlike the object) or 'object' (the object's own colours: a background that a
    colour model alone cannot tell from the object)."""
    noise_sigma: float = 0.0
    """Standard deviation of Gaussian sensor noise added before quantisation, in 8-bit grey levels."""


# ----------------------------------------------------------------------------------- meshes


def frame_with_hole(outer=(0.12, 0.09), inner=(0.05, 0.035), height=0.045, hole_offset=(0.015, 0.0)):
    """A watertight rectangular plate with a rectangular through-hole: flat faces, sharp edges.

    Returns vertices (N,3) and triangles (M,3), base on z = 0, centred on the origin (metres).
    """
    ox, oy = outer[0] / 2, outer[1] / 2
    ix, iy = inner[0] / 2, inner[1] / 2
    cx, cy = hole_offset
    outer_ring = [(-ox, -oy), (ox, -oy), (ox, oy), (-ox, oy)]
    inner_ring = [(cx - ix, cy - iy), (cx + ix, cy - iy), (cx + ix, cy + iy), (cx - ix, cy + iy)]
    verts = []
    for z in (0.0, height):
        for x, y in outer_ring + inner_ring:
            verts.append((x, y, z))
    verts = np.array(verts)
    # indices: bottom outer 0-3, bottom inner 4-7, top outer 8-11, top inner 12-15
    tris = []
    for k in range(4):
        a, b = k, (k + 1) % 4
        # top face (normal +z): ring between outer a,b and inner a,b
        tris += [(8 + a, 8 + b, 12 + b), (8 + a, 12 + b, 12 + a)]
        # bottom face (normal -z)
        tris += [(a, 4 + b, b), (a, 4 + a, 4 + b)]
        # outer wall (normal outward)
        tris += [(a, b, 8 + b), (a, 8 + b, 8 + a)]
        # inner wall (normal towards the hole axis)
        tris += [(4 + a, 12 + b, 4 + b), (4 + a, 12 + a, 12 + b)]
    return verts, np.array(tris, dtype=np.int32)


def _box(lo, hi):
    import open3d as o3d

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    return m


def thin_structure():
    """A small truss: four thin posts (4 mm) under a thin top frame, like a wire stand."""
    import open3d as o3d

    parts = []
    s, h, r = 0.05, 0.09, 0.002
    for x in (-s, s):
        for y in (-s, s):
            c = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=12)
            c.translate((x, y, h / 2))
            parts.append(c)
    for (a, b) in [((-s, -s), (s, -s)), ((s, -s), (s, s)), ((s, s), (-s, s)), ((-s, s), (-s, -s))]:
        lo = np.minimum(a, b) - r
        hi = np.maximum(a, b) + r
        parts.append(_box((lo[0], lo[1], h - 2 * r), (hi[0], hi[1], h)))
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int32)


# ----------------------------------------------------------------------------------- textures


def _hash01(ix, iy, iz, seed):
    """Deterministic pseudo-random value in [0,1) per integer lattice point."""
    h = (ix.astype(np.uint64) * np.uint64(73856093)) ^ (iy.astype(np.uint64) * np.uint64(19349663)) \
        ^ (iz.astype(np.uint64) * np.uint64(83492791)) ^ np.uint64(seed * 2654435761 % (1 << 32))
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


def value_noise(p: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0,1] at (N,3) points for lattice spacing ``cell`` (metres)."""
    q = p / cell
    i0 = np.floor(q).astype(np.int64)
    f = q - i0
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out += w * _hash01(i0[:, 0] + dx + (1 << 20), i0[:, 1] + dy + (1 << 20),
                                   i0[:, 2] + dz + (1 << 20), seed)
    return out


def stripe_texture(p: np.ndarray, palette: np.ndarray, period: float = 0.01) -> np.ndarray:
    """A checker of ``period`` repeated over the whole surface: every patch looks like every other."""
    t = ((np.floor(p[:, 0] / (period / 2)) + np.floor(p[:, 1] / (period / 2)) + np.floor(p[:, 2] / (period / 2))) % 2)
    return palette[0] * (1 - t)[:, None] + palette[1] * t[:, None]


def solid_texture(p: np.ndarray, seed: int, palette: np.ndarray) -> np.ndarray:
    """(N,3) points -> (N,3) RGB in [0,1]: multi-octave noise, sharpened into blobs and edges."""
    n = np.zeros(len(p))
    for k, (cell, amp) in enumerate([(0.02, 0.45), (0.008, 0.35), (0.003, 0.2)]):
        n += amp * value_noise(p, cell, seed * 7 + k)
    t = 0.5 + 0.5 * np.tanh(8.0 * (n - 0.5))
    t2 = value_noise(p, 0.012, seed * 7 + 5)
    c = palette[0] * (1 - t)[:, None] + palette[1] * t[:, None]
    return np.clip(c * (0.75 + 0.5 * t2)[:, None], 0, 1)


# ----------------------------------------------------------------------------------- scenes


@dataclass
class SceneSpec:
    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    textured: bool = True
    ground: bool = True
    ground_half_size: float = 0.3
    marker_ids: list = field(default_factory=lambda: [7, 23])
    target_z: float = 0.02


def scene_spec(name: str) -> SceneSpec:
    if name in ("turntable", "far"):
        v, t = frame_with_hole()
        return SceneSpec(name, v, t)
    if name == "thin":
        v, t = thin_structure()
        return SceneSpec(name, v, t, target_z=0.045)
    if name == "textureless":
        v, t = frame_with_hole()
        return SceneSpec(name, v, t, textured=False, ground=False)
    if name == "flat":  # a 1 mm plate on the ground: all structure in one plane
        v, t = frame_with_hole(height=0.001)
        return SceneSpec(name, v, t, target_z=0.0)
    raise ValueError(f"unknown synthetic scene '{name}' (known: {', '.join(SCENES)})")


def marker_layout(spec: SceneSpec, size: float):
    """Marker centres on the ground, clear of the object; returns list of (id, corners (4,3))."""
    out = []
    centres = [(0.13, -0.13), (-0.13, 0.13)]
    for mid, (x, y) in zip(spec.marker_ids, centres):
        h = size / 2
        # ArUco corner order: top-left, top-right, bottom-right, bottom-left as printed,
        # the marker's image x along world +x and image y along world -y.
        corners = np.array([[x - h, y + h, 0], [x + h, y + h, 0], [x + h, y - h, 0], [x - h, y - h, 0]])
        out.append((mid, corners))
    return out


def _marker_bitmaps(ids, pixels=240):
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    # a white quiet zone of one module around the marker so detectors find its border
    bitmaps = {}
    for mid in ids:
        img = cv2.aruco.generateImageMarker(dictionary, mid, pixels)
        bitmaps[mid] = img.astype(np.float64) / 255.0
    return bitmaps


def camera_ring(opts: SynthOptions, target_z: float):
    """Cameras on rings around the z axis, alternating elevations, all looking at the object."""
    rng = np.random.default_rng(opts.seed)
    frames = []
    f = 0.5 * opts.width / math.tan(math.radians(opts.fov_deg) / 2)
    K = np.array([[f, 0, opts.width / 2], [0, f, opts.height / 2], [0, 0, 1.0]])
    if opts.rig == "rotation":
        el = math.radians(opts.elevations_deg[0])
        centre = np.array([opts.radius_m * math.cos(el), 0.0, opts.radius_m * math.sin(el) + target_z])
        for i in range(opts.views):
            # pan across the object and the ground around it; the eye stays within baseline_m
            a = 2 * math.pi * i / opts.views
            eye = centre + opts.baseline_m * np.array([0.0, math.cos(a), math.sin(a)]) * 0.5
            target = np.array([0.0, 0.0, target_z]) + 0.09 * np.array([math.cos(a), math.sin(a), 0.0])
            frames.append(Frame(name=f"{i:04d}.{opts.image_format}", K=K.copy(), width=opts.width,
                                height=opts.height, c2w=look_at(eye, target)))
        return frames
    if opts.rig != "ring":
        raise ValueError(f"unknown camera rig '{opts.rig}' (ring or rotation)")
    n_el = len(opts.elevations_deg)
    for i in range(opts.views):
        az = 2 * math.pi * i / opts.views + rng.uniform(-0.05, 0.05)
        el = math.radians(opts.elevations_deg[i % n_el]) + rng.uniform(-0.03, 0.03)
        r = opts.radius_m * (1 + rng.uniform(-0.05, 0.05))
        eye = np.array([r * math.cos(el) * math.cos(az), r * math.cos(el) * math.sin(az),
                        r * math.sin(el) + target_z])
        target = np.array([0, 0, target_z]) + rng.uniform(-0.005, 0.005, 3)
        c2w = look_at(eye, target)
        frames.append(Frame(name=f"{i:04d}.{opts.image_format}", K=K.copy(), width=opts.width,
                            height=opts.height, c2w=c2w))
    return frames


def render_view(scene, spec: SceneSpec, frame: Frame, opts: SynthOptions, markers, bitmaps):
    """Ray cast one view at ``supersample``² rays per pixel; returns RGB (H,W,3) and alpha (H,W)."""
    import open3d as o3d

    ss = opts.supersample
    H, W = frame.height * ss, frame.width * ss
    K = frame.K.copy()
    K[:2] *= ss
    uv = pixel_centers(H, W)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    d = np.stack([x, y, np.ones_like(x)], -1) @ frame.c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(frame.c2w[:3, 3], d.shape)
    rays = o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32))
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    valid = np.isfinite(t)
    p = o + d * np.where(valid, t, 0)[:, None]
    # background: soft vertical gradient (no texture, so it does not feed SfM)
    rgb = np.empty((len(d), 3))
    rgb[:] = (0.55 + 0.15 * (uv[:, 1:2] / H)) * np.array([0.85, 0.88, 0.92])
    obj = valid & (gid == 0)
    gnd = valid & (gid == 1)
    albedo = np.zeros((len(d), 3))
    if spec.textured and opts.texture == "stripes":
        albedo[obj] = stripe_texture(p[obj], np.array([[0.75, 0.35, 0.15], [0.95, 0.9, 0.7]]))
    elif spec.textured:
        albedo[obj] = solid_texture(p[obj], opts.seed + 1, np.array([[0.75, 0.35, 0.15], [0.95, 0.9, 0.7]]))
    else:
        albedo[obj] = np.array([0.7, 0.7, 0.72])
    if gnd.any():
        gnd_palette = np.array([[0.2, 0.25, 0.3], [0.75, 0.8, 0.8]]) if opts.ground_palette == "own" else \
            np.array([[0.75, 0.35, 0.15], [0.95, 0.9, 0.7]])
        albedo[gnd] = stripe_texture(p[gnd], gnd_palette) if opts.texture == "stripes" else \
            solid_texture(p[gnd], opts.seed + 2, gnd_palette)
        for mid, corners in markers:
            # map ground point into the marker's unit square
            u_ax = corners[1] - corners[0]
            v_ax = corners[3] - corners[0]
            rel = p[gnd] - corners[0]
            mu = rel @ u_ax / (u_ax @ u_ax)
            mv = rel @ v_ax / (v_ax @ v_ax)
            # white border of 1/6 marker size around it
            border = 1.0 / 6.0
            inside = (mu > -border) & (mu < 1 + border) & (mv > -border) & (mv < 1 + border)
            bm = bitmaps[mid]
            n = bm.shape[0]
            core = inside & (mu >= 0) & (mu < 1) & (mv >= 0) & (mv < 1)
            val = np.ones(len(mu))
            ij = np.clip((np.stack([mv, mu], -1) * n).astype(int), 0, n - 1)
            val[core] = bm[ij[core, 0], ij[core, 1]]
            sub = albedo[gnd]
            sub[inside] = (0.05 + 0.9 * val[inside])[:, None]
            albedo[gnd] = sub
    # make normals face the camera, then Lambert + ambient + Blinn-Phong highlight
    flip = (normals * d).sum(-1) > 0
    normals[flip] *= -1
    light = np.array([0.3, -0.4, 0.87])
    light /= np.linalg.norm(light)
    lam = np.clip(normals @ light, 0, 1)
    shade = 0.45 + 0.55 * lam
    lit = albedo * shade[:, None]
    if opts.specular > 0:
        half = light[None] - d
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        spec_term = np.clip((normals * half).sum(-1), 0, 1) ** 40
        lit += opts.specular * spec_term[:, None] * obj[:, None]
    surf = obj | gnd
    rgb[surf] = np.clip(lit[surf], 0, 1)
    alpha = obj.astype(np.float64)
    rgb = rgb.reshape(frame.height, ss, frame.width, ss, 3).mean((1, 3))
    alpha = alpha.reshape(frame.height, ss, frame.width, ss).mean((1, 3))
    depth = np.where(valid, t, np.inf).reshape(frame.height, ss, frame.width, ss)[:, ss // 2, :, ss // 2]
    return rgb, alpha, depth


def render_scene(name: str, out_dir: Path, opts: SynthOptions | None = None, progress: bool = True) -> Path:
    """Render scene ``name`` into ``out_dir``; returns out_dir."""
    import cv2
    import open3d as o3d
    from tqdm import tqdm

    opts = opts or SynthOptions()
    if name == "far" and not any(opts.offset_m):
        opts.offset_m = (1.0e5, -2.0e5, 30.0)
    spec = scene_spec(name)
    if name == "textureless":
        opts.marker = False
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "masks").mkdir(exist_ok=True)

    scene = o3d.t.geometry.RaycastingScene()
    obj = o3d.t.geometry.TriangleMesh()
    obj.vertex.positions = o3d.core.Tensor(spec.vertices.astype(np.float32))
    obj.triangle.indices = o3d.core.Tensor(spec.triangles.astype(np.int32))
    scene.add_triangles(obj)
    if spec.ground:
        g = spec.ground_half_size
        gv = np.array([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]], np.float32)
        gt = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        ground = o3d.t.geometry.TriangleMesh()
        ground.vertex.positions = o3d.core.Tensor(gv)
        ground.triangle.indices = o3d.core.Tensor(gt)
        scene.add_triangles(ground)
    markers = marker_layout(spec, opts.marker_size_m) if (opts.marker and spec.ground) else []
    bitmaps = _marker_bitmaps([m for m, _ in markers]) if markers else {}

    # rendering happens in the local frame (float32 ray casting); the offset is applied to the
    # written cameras and mesh only, in float64
    frames = camera_ring(opts, spec.target_z)
    offset = np.asarray(opts.offset_m, dtype=np.float64)
    written = []
    noise = np.random.default_rng(opts.seed + 1)
    for fr in tqdm(frames, desc=f"render {name}", disable=not progress, unit="view"):
        rgb, alpha, depth = render_view(scene, spec, fr, opts, markers, bitmaps)
        levels = np.clip(rgb, 0, 1)[..., ::-1] * (255 * opts.exposure)
        if opts.noise_sigma > 0:
            levels = levels + noise.normal(0.0, opts.noise_sigma, levels.shape)
        bgr = np.clip(levels + 0.5, 0, 255).astype(np.uint8)
        path = out_dir / "images" / fr.name
        if opts.image_format == "jpg":
            cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality])
        else:
            cv2.imwrite(str(path), bgr)
        cv2.imwrite(str(out_dir / "masks" / (Path(fr.name).stem + ".png")),
                    (alpha * 255 + 0.5).astype(np.uint8))
        c2w = fr.c2w.copy()
        c2w[:3, 3] = c2w[:3, 3] * opts.scale + offset
        written.append(Frame(fr.name, fr.K, fr.width, fr.height, c2w))

    write_transforms_json(out_dir / "transforms.json", written)
    verts = spec.vertices.astype(np.float64) * opts.scale + offset
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                     o3d.utility.Vector3iVector(spec.triangles))
    o3d.io.write_triangle_mesh(str(out_dir / "ground_truth.ply"), mesh, write_ascii=False)
    info = {
        "scene": name, "units": "m", "options": asdict(opts),
        "object_bounds_m": [(verts.min(0)).tolist(), (verts.max(0)).tolist()],
        "markers": [{"id": int(mid), "dictionary": "DICT_4X4_50", "size_m": opts.marker_size_m * opts.scale,
                     "corners_m": (c * opts.scale + offset).tolist()} for mid, c in markers],
        "ground_plane_z_m": float(offset[2]) if spec.ground else None,
        "expected_sfm": "fail" if name == "textureless" else "success",
    }
    (out_dir / "scene.json").write_text(json.dumps(info, indent=2))
    return out_dir
