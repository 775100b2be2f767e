"""The textured copy of the exported mesh (mesh.texture): UVs by xatlas, texels coloured from the
photos, written as OBJ + MTL + PNG and as a GLB with the same texture; then judged on the held-out
photos beside the vertex-coloured mesh and the field.

Per texel, every view that sees its point (in front, in the frame, not occluded: a ray cast back to the
camera through open3d's Embree scene) gives its bilinear photo colour, weighted by the pixels it spends
on that bit of surface (vision.texture.view_weight) raised to ``view_power``: the best view dominates and
the seam between two best views is blended. Each view's brightness is first matched to the consensus
(vision.texture.exposure_gains). Texels no view sees take their face's colour filled in from the seen
neighbours; the gutters between charts take the nearest chart's colour, so that mipmaps do not bleed.

The held-out figure is honest: the atlas that is judged is baked from the training views alone (the
exported one from every view), on the pixels where the mesh covers the held-out photo, the same pixels
for the three sources.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from vision import texture as tex


class View:
    """One undistorted photo (rays/images, float RGB in [0, 1]) with its pinhole camera in the mesh's
    working frame (the SfM world)."""

    def __init__(self, name: str, K, c2w, rgb: np.ndarray):
        self.name, self.K, self.c2w, self.rgb = name, np.asarray(K, np.float64), np.asarray(c2w, np.float64), rgb
        self.height, self.width = rgb.shape[:2]


def load_photos(cams: list, images_dir: Path) -> list[View]:
    import cv2

    from stages.base import StageError

    out = []
    for c in cams:
        path = images_dir / (c["name"] + ".png")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise StageError(f"{path}: cannot be read as an image; rerun the `rays` stage (--from rays)")
        out.append(View(c["name"], c["K"], c["c2w_world"], img[..., ::-1].astype(np.float32) / 255.0))
    return out


# ----------------------------------------------------------------------------------------- unwrap


def unwrap(vertices, triangles, resolution: int, charts_per_mesh: int):
    """xatlas UVs for the mesh: (F,3) per-corner UV indices ``ft`` into (M,2) ``vt`` in [0, 1], and the
    (M,) original vertex of each UV vertex. Charts are capped at 1/``charts_per_mesh`` of the area:
    xatlas then grows many small charts quickly (190 k faces: 4 s against 56 s uncapped)."""
    import xatlas

    v = np.asarray(vertices, np.float64)
    # xatlas's tolerances are absolute: a 4 cm object in metres unwraps to nothing. UVs do not change
    # with a similarity, so the mesh is unwrapped centred and scaled to a unit diagonal
    v = ((v - v.mean(0)) / max(float(np.linalg.norm(np.ptp(v, axis=0))), 1e-300)).astype(np.float32)
    f = np.asarray(triangles, np.uint32)
    tri = v[f].astype(np.float64)
    area = 0.5 * float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
    atlas = xatlas.Atlas()
    atlas.add_mesh(v, f)
    charts = xatlas.ChartOptions()
    charts.max_chart_area = area / max(charts_per_mesh, 1)
    charts.max_iterations = 1
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = 2
    pack.bilinear = True
    pack.blockAlign = True
    atlas.generate(charts, pack, verbose=False)
    vmapping, ft, vt = atlas[0]
    return (np.asarray(ft, np.int64), np.asarray(vt, np.float64), np.asarray(vmapping, np.int64),
            {"charts": int(atlas.chart_count), "utilization": round(float(atlas.utilization), 4)})


TEXELS_PER_FACE = 8
"""A face smaller than a texel covers no texel centre and takes its colour from its neighbours' texels:
the atlas gives each face about this many, however small the photos."""


def atlas_size(vertices, triangles, views: list, cap: int, utilization: float = 0.6) -> tuple[int, float]:
    """The atlas side (a power of two, 256 .. cap) that gives each face about the texels its best view
    gives it pixels, and at least TEXELS_PER_FACE; and that pixel count (visibility ignored: an upper
    bound)."""
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(triangles)]
    centre = tri.mean(1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    n /= np.maximum(2 * area[:, None], 1e-300)
    best = np.zeros(len(tri))
    for view in views:
        w, _ = tex.view_weight(centre, n, view.K, view.c2w, view.width, view.height)
        best = np.maximum(best, w)
    pixels = float((area * best).sum())
    texels = max(pixels, TEXELS_PER_FACE * len(tri)) / utilization
    side = int(2 ** np.ceil(np.log2(max(np.sqrt(texels), 1.0))))
    return int(np.clip(side, 256, cap)), pixels


# ------------------------------------------------------------------------------------------- bake


def _scene(vertices, triangles, origin):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    # float32 inside Embree: coordinates relative to the mesh's centre keep far-from-origin scenes exact
    scene.add_triangles(o3d.core.Tensor((np.asarray(vertices, np.float64) - origin).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return scene


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,C) float32 bilinear samples of an (H,W,C) image at (N,2) continuous pixel coordinates (centres
    at +0.5), the edge pixels repeated outside."""
    import cv2

    n = len(uv)
    if n == 0:
        return np.zeros((0, image.shape[2]), np.float32)
    cols = 4096  # cv2.remap wants maps under 32767 on a side
    rows = -(-n // cols)
    maps = np.zeros((2, rows * cols), np.float32)
    maps[:, :n] = (np.asarray(uv, np.float64) - 0.5).T
    out = cv2.remap(image, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n].astype(np.float32)


def view_samples(scene, origin, points, normals, views: list, offset: float):
    """For every view: (idx, weight, rgb) of the texels it sees (unoccluded, in front, in its frame)."""
    import open3d as o3d

    out = []
    for view in views:
        w, uv = tex.view_weight(points, normals, view.K, view.c2w, view.width, view.height)
        idx = np.flatnonzero(w > 0)
        if len(idx):
            p = points[idx] - origin
            to_cam = (view.c2w[:3, 3] - origin) - p
            dist = np.linalg.norm(to_cam, axis=1)
            # start a little off the surface, stop just short of the camera: only what lies between occludes
            start = p + normals[idx] * offset
            rays = np.concatenate([start, to_cam], 1).astype(np.float32)
            hit = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=0.999).numpy().astype(bool)
            keep = ~hit & (dist > offset)
            idx = idx[keep]
        out.append((idx, w[idx].astype(np.float32), bilinear(view.rgb, uv[idx])))
    return out


def blend(samples: list, n_texels: int, power: float, exposure_match: bool):
    """(T,3) the weighted mean colour of the views' samples, (T,) whether any view saw the texel, and
    the views' gains."""
    V = len(samples)
    weighted = [(idx, np.asarray(w, np.float64) ** power, rgb) for idx, w, rgb in samples]
    gains = tex.exposure_gains(weighted, n_texels) if exposure_match and V > 1 else np.ones(V)
    colour, seen = tex.blend_views(weighted, n_texels, gains)
    return np.clip(colour, 0.0, 1.0), seen, gains


def atlas_image(colour, seen, flat, face_index, triangles, size: int, adjacency):
    """The (S,S,3) float atlas: seen texels their colour, unseen texels of a face its filled-in face
    colour, the gutters the nearest texel's. Returns it and the area fraction of faces no view saw."""
    F = len(triangles)
    face_of = face_index.reshape(-1)[flat]
    acc = np.zeros((F, 3))
    cnt = np.zeros(F)
    np.add.at(acc, face_of[seen], colour[seen])
    np.add.at(cnt, face_of[seen], 1.0)
    face_seen = cnt > 0
    face_colour = tex.fill_unseen_faces(np.where(face_seen[:, None], acc / np.maximum(cnt, 1)[:, None], 0.0),
                                        face_seen, adjacency)
    texel_colour = np.where(seen[:, None], colour, face_colour[face_of])
    atlas = np.zeros((size * size, 3))
    atlas[flat] = texel_colour
    filled = np.zeros(size * size, bool)
    filled[flat] = True
    atlas = tex.dilate_atlas(atlas.reshape(size, size, 3), filled.reshape(size, size))
    return atlas, face_seen


FIELD_REACH_VOXELS = 4.0
"""A texel's field ray starts this many of the field's voxels outside the mesh and ends as far inside."""
FIELD_MIN_OPACITY = 0.5
"""Below this accumulated opacity along its short ray the field has no surface there: the texel keeps
its colour from the photos."""


def field_colours(nerf_dir: Path, rays_dir: Path, points, normals, device: str = "cpu", chunk: int = 65536):
    """Each point's colour as the trained field renders it, looking at it along the inward normal
    (nerfstudio's exporter's way): (T,3) in the photos' exposure, with the background the field saw
    through taken out, and (T,) the opacity along the ray."""
    import torch

    from stages.nerf.model import load_model, render_view_outputs
    from vision.geometry import apply_transform

    model, spec = load_model(Path(nerf_dir), device)
    world_from_norm = np.asarray(json.loads((Path(rays_dir) / "scene.json").read_text())["world_from_norm"], np.float64)
    norm_from_world = np.linalg.inv(world_from_norm)
    p = apply_transform(norm_from_world, np.asarray(points, np.float64))
    n = np.asarray(normals, np.float64) @ norm_from_world[:3, :3].T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    aabb = np.asarray(spec["aabb"], np.float64)
    voxel = float(np.min((aabb[1] - aabb[0]) / np.asarray(spec["res"], np.float64)))
    reach = FIELD_REACH_VOXELS * voxel
    o = torch.from_numpy((p + reach * n).astype(np.float32)).to(device)
    d = torch.from_numpy((-n).astype(np.float32)).to(device)
    nf = torch.tensor([0.0, 2.0 * reach], dtype=torch.float32, device=device).expand(len(p), 2)
    bg = torch.tensor(spec["background"], dtype=torch.float32, device=device)
    out = render_view_outputs(model, o, d, nf, bg, chunk, normals=False)
    op = np.asarray(out["opacity"], np.float64)
    rgb = np.asarray(out["rgb"], np.float64)
    surface = (rgb - (1.0 - op)[:, None] * np.asarray(spec["background"], np.float64)) / np.maximum(op, 1e-6)[:, None]
    return np.clip(surface / float(spec.get("exposure_gain", 1.0)), 0.0, 1.0), op


# ------------------------------------------------------------------------------------------ write


def write_obj(out_dir: Path, vertices, triangles, vt, ft, atlas_u8: np.ndarray, note: str, stem: str = "mesh") -> dict:
    """<stem>.obj (vertices shared as in the untextured mesh, corners indexing vt), <stem>.mtl,
    <stem>_albedo.png."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / f"{stem}_albedo.png"
    cv2.imwrite(str(png), atlas_u8[..., ::-1])
    (out_dir / f"{stem}.mtl").write_text(
        "# made by the photogrammetry pipeline\nnewmtl textured\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
        f"map_Kd {png.name}\n")
    f = np.asarray(triangles, np.int64) + 1
    t = np.asarray(ft, np.int64) + 1
    lines = [f"# {note}", f"mtllib {stem}.mtl"]
    lines += [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in np.asarray(vertices, np.float64)]
    lines += [f"vt {a:.7f} {b:.7f}" for a, b in np.asarray(vt, np.float64)]
    lines.append("usemtl textured")
    lines += [f"f {a}/{x} {b}/{y} {c}/{z}" for (a, b, c), (x, y, z) in zip(f, t)]
    (out_dir / f"{stem}.obj").write_text("\n".join(lines) + "\n")
    return {"obj": f"textured/{stem}.obj", "mtl": f"textured/{stem}.mtl", "png": f"textured/{stem}_albedo.png"}


def write_glb(path: Path, vertices_m, triangles, vt, ft, vmapping, atlas_u8: np.ndarray) -> None:
    """The GLB (metres, as glTF defines): one vertex per UV vertex (glTF has one index per corner), the
    atlas as the material's baseColorTexture."""
    import trimesh
    from PIL import Image

    v = np.asarray(vertices_m, np.float64)[vmapping]
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(atlas_u8), metallicFactor=0.0,
                                                   roughnessFactor=1.0, doubleSided=True)
    visual = trimesh.visual.TextureVisuals(uv=np.asarray(vt, np.float64), material=material)
    mesh = trimesh.Trimesh(vertices=v, faces=np.asarray(ft), visual=visual, process=False)
    mesh.export(path)


PREVIEW_MAX_FACES = 40000
"""The report's 3-D view shows a copy of at most this many faces (a page must stay light)."""
PREVIEW_ATLAS = 1024


def bake(v_world, triangles, views: list, cfg, size: int):
    """Unwrap and colour a mesh from the photos at ``size`` texels: (ft, vt, vmapping, atlas uint8)."""
    v_world = np.asarray(v_world, np.float64)
    f = np.asarray(triangles, np.int64)
    ft, vt, vmapping, _ = unwrap(v_world, f, size, cfg.charts_per_mesh)
    face_index, bary = tex.rasterize_uv(vt[ft], size)
    points, normals, flat = tex.texel_points(v_world, f, face_index, bary)
    origin = v_world.mean(0)
    edge = float(np.median(np.linalg.norm(v_world[f[:, 1]] - v_world[f[:, 0]], axis=1)))
    samples = view_samples(_scene(v_world, f, origin), origin, points, normals, views, 0.5 * edge)
    colour, seen, _ = blend(samples, len(flat), cfg.view_power, cfg.exposure_match)
    atlas, _ = atlas_image(colour, seen, flat, face_index, f, size, tex.face_adjacency(f))
    return ft, vt, vmapping, (np.clip(atlas, 0, 1) * 255 + 0.5).astype(np.uint8)


def preview(out_dir: Path, v_world, v_out, triangles, views: list, cfg) -> None:
    """preview.npz (positions in the files' frame, indices, uvs) + preview_albedo.png: the mesh decimated
    to PREVIEW_MAX_FACES and textured the same way at PREVIEW_ATLAS texels, for the report's 3-D view."""
    import cv2
    import open3d as o3d

    v_world = np.asarray(v_world, np.float64)
    v_out = np.asarray(v_out, np.float64)
    f = np.asarray(triangles, np.int64)
    if len(f) > PREVIEW_MAX_FACES:
        # decimated in the files' frame, carried back to the photos' frame by the same similarity
        A = np.c_[v_out, np.ones(len(v_out))]
        world_from_out = np.linalg.lstsq(A, v_world, rcond=None)[0]
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v_out), o3d.utility.Vector3iVector(f.astype(np.int32)))
        m = m.simplify_quadric_decimation(PREVIEW_MAX_FACES)
        v_out, f = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
        v_world = np.c_[v_out, np.ones(len(v_out))] @ world_from_out
    ft, vt, vmapping, atlas = bake(v_world, f, views, cfg, PREVIEW_ATLAS)
    cv2.imwrite(str(out_dir / "preview_albedo.png"), atlas[..., ::-1])
    np.savez_compressed(out_dir / "preview.npz", positions=v_out[vmapping].astype(np.float32),
                        indices=ft.astype(np.uint32), uvs=vt.astype(np.float32))


def textured_cad_copy(out_dir: Path, v_out, triangles, world_from_output, cams: list, rays_dir: Path, cfg,
                      note: str) -> dict:
    """The CAD copy's own atlas (its decimated faces need their own UVs): textured/mesh_cad.obj + .mtl +
    mesh_cad_albedo.png, the atlas sized as the full mesh's is."""
    from vision.geometry import apply_transform

    t0 = time.perf_counter()
    views = load_photos(cams, rays_dir / "images")
    v_world = apply_transform(np.asarray(world_from_output, np.float64), np.asarray(v_out, np.float64))
    size, _ = atlas_size(v_world, triangles, views, cfg.texture_size)
    ft, vt, _, atlas = bake(v_world, triangles, views, cfg, size)
    files = write_obj(out_dir / "textured", v_out, triangles, vt, ft, atlas, note, stem="mesh_cad")
    return {"files": files, "atlas_size": size, "seconds": round(time.perf_counter() - t0, 2)}


# ------------------------------------------------------------------------------------------ judge


def cover(scene, origin, view: View):
    """Cast one ray per pixel centre of the view: (H,W) face index (-1: the mesh misses) and (H,W,2)
    the barycentric (b1, b2) of the hit."""
    import open3d as o3d

    from vision.geometry import pixel_centers, pixels_to_rays

    o, d = pixels_to_rays(pixel_centers(view.height, view.width), view.K, view.c2w)
    rays = np.concatenate([o - origin, d], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    ids = hit["primitive_ids"].numpy().astype(np.int64)
    ids[ids == int(o3d.t.geometry.RaycastingScene.INVALID_ID)] = -1
    return ids.reshape(view.height, view.width), hit["primitive_uvs"].numpy().reshape(view.height, view.width, 2)


def judge_views(scene, origin, views: list, triangles, colours, photo_colours, vt, ft, atlas, field_dir: Path | None,
                out_dir: Path | None = None):
    """Per held-out view, PSNR (dB) on the pixels the mesh covers of: the textured mesh, the exported
    vertex colours (the fusion's: they may have seen the held-out photos), vertex colours from the same
    training photos as the atlas (``photo_colours``, the fair comparison) and, where the nerf stage left
    its held-out renders, the field. With ``out_dir``, each view's textured render | photo goes there as
    <stem>.png (black where the mesh misses), for people to judge."""
    import cv2

    rows = []
    for view in views:
        ids, b = cover(scene, origin, view)
        m = ids >= 0
        row = {"name": view.name, "covered_fraction": round(float(m.mean()), 4)}
        if not m.any():
            rows.append(row)
            continue
        f = ids[m]
        w = np.stack([1 - b[m][:, 0] - b[m][:, 1], b[m][:, 0], b[m][:, 1]], 1)
        corners = np.asarray(triangles)[f]
        vert = np.einsum("nk,nkc->nc", w, np.asarray(colours, np.float64)[corners])
        vert_photo = np.einsum("nk,nkc->nc", w, np.asarray(photo_colours, np.float64)[corners])
        uv = np.einsum("nk,nkc->nc", w, vt[ft[f]])
        textured = tex.sample_atlas(atlas, uv)
        photo = view.rgb[m].astype(np.float64)
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            render = np.zeros_like(view.rgb)
            render[m] = textured
            pair = np.concatenate([render, view.rgb], 1)
            cv2.imwrite(str(out_dir / (Path(view.name).stem + ".png")), (np.clip(pair[..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8))
        row["psnr_textured_db"] = round(tex.masked_psnr(textured, photo, np.ones(len(f), bool)), 3)
        row["psnr_vertex_db"] = round(tex.masked_psnr(vert, photo, np.ones(len(f), bool)), 3)
        row["psnr_vertex_photos_db"] = round(tex.masked_psnr(vert_photo, photo, np.ones(len(f), bool)), 3)
        render = field_dir / (Path(view.name).stem + ".png") if field_dir is not None else None
        pair = cv2.imread(str(render), cv2.IMREAD_COLOR) if render is not None and render.exists() else None
        if pair is not None and pair.shape[0] == view.height and pair.shape[1] == 2 * view.width:
            field = pair[:, :view.width, ::-1].astype(np.float64) / 255.0
            row["psnr_field_db"] = round(tex.masked_psnr(field[m], photo, np.ones(len(f), bool)), 3)
        rows.append(row)
    return rows


def vertex_colours(scene, origin, vertices, triangles, views: list, offset: float, cfg) -> np.ndarray:
    """(V,3) each vertex's colour blended from ``views`` as the atlas's texels are (area-weighted vertex
    normals), the seen neighbours' for a vertex no view sees."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    n = np.zeros_like(v)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], cross)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    colour, seen, _ = blend(view_samples(scene, origin, v, n, views, offset), len(v), cfg.view_power,
                            cfg.exposure_match)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return tex.fill_unseen_faces(colour, seen, (np.concatenate([edges[:, 0], edges[:, 1]]),
                                                np.concatenate([edges[:, 1], edges[:, 0]])))


# ------------------------------------------------------------------------------------------- step


def textured_export(out_dir: Path, v_world, v_out, triangles, colours, cams: list, rays_dir: Path,
                    held_names: list, field_dir: Path | None, cfg, metres_per_output_unit: float, note: str,
                    log=print, device: str = "cpu") -> dict:
    """The whole step: unwrap, bake from every view (exported) and from the training views (judged), write
    OUT/mesh/textured/, judge on the held-out views. Returns the figures for mesh.json."""
    t0 = time.perf_counter()
    f = np.asarray(triangles, np.int64)
    views = load_photos(cams, rays_dir / "images")
    size, pixels = atlas_size(v_world, f, views, cfg.texture_size)
    try:
        ft, vt, vmapping, charts = unwrap(v_world, f, size, cfg.charts_per_mesh)
    except Exception as e:  # noqa: BLE001 - a failed unwrap must not cost the user the mesh
        log(f"[mesh] warning: no textured copy: xatlas could not unwrap the mesh ({type(e).__name__}: {e}); "
            "the vertex-coloured files are complete")
        return {"skipped": f"xatlas failed: {e}"}
    t_unwrap = time.perf_counter() - t0
    face_index, bary = tex.rasterize_uv(vt[ft], size)
    points, normals, flat = tex.texel_points(v_world, f, face_index, bary)
    del bary
    origin = np.asarray(v_world, np.float64).mean(0)
    scene = _scene(v_world, f, origin)
    edge = float(np.median(np.linalg.norm(np.asarray(v_world)[f[:, 1]] - np.asarray(v_world)[f[:, 0]], axis=1)))
    samples = view_samples(scene, origin, points, normals, views, 0.5 * edge)
    adjacency = tex.face_adjacency(f)
    colour, seen, gains = blend(samples, len(flat), cfg.view_power, cfg.exposure_match)
    field_figures, field_colour = {}, None
    if cfg.source == "field":
        if field_dir is None or not (field_dir.parent / "model.pt").is_file():
            log("[mesh] warning: mesh.texture.source is 'field' but no field was trained: the texture is from the photos")
        else:
            t_field = time.perf_counter()
            field_colour, op = field_colours(field_dir.parent, rays_dir, points, normals, device)
            field_ok = op >= FIELD_MIN_OPACITY
            colour = np.where(field_ok[:, None], field_colour, colour)
            seen = seen | field_ok
            field_figures = {"field_texels_fraction": round(float(field_ok.mean()), 4),
                             "field_seconds": round(time.perf_counter() - t_field, 2)}
    atlas, _ = atlas_image(colour, seen, flat, face_index, f, size, adjacency)
    atlas_u8 = (np.clip(atlas, 0, 1) * 255 + 0.5).astype(np.uint8)
    t_bake = time.perf_counter() - t0 - t_unwrap
    files = write_obj(out_dir / "textured", v_out, f, vt, ft, atlas_u8, note)
    write_glb(out_dir / "textured" / "mesh.glb", np.asarray(v_out, np.float64) * metres_per_output_unit, f, vt, ft,
              vmapping, atlas_u8)
    files["glb"] = "textured/mesh.glb"
    t_preview = time.perf_counter()
    try:
        preview(out_dir / "textured", v_world, v_out, f, views, cfg)
    except Exception as e:  # noqa: BLE001 - the report's view then shows the vertex colours
        log(f"[mesh] warning: no light textured copy for the report's 3-D view ({type(e).__name__}: {e})")
    t_preview = time.perf_counter() - t_preview
    # which faces a photo sees, judged at their centres (a face smaller than a texel has no texel of its own)
    tri = np.asarray(v_world, np.float64)[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    face_seen = np.zeros(len(f), bool)
    for idx, _, _ in view_samples(scene, origin, tri.mean(1), cross / np.maximum(2 * area[:, None], 1e-300), views,
                                  0.5 * edge):
        face_seen[idx] = True
    unseen_area = float(area[~face_seen].sum() / max(area.sum(), 1e-300))
    figures = {"files": files, "source": cfg.source if field_colour is not None else "photos", **field_figures,
               "atlas_size": size, "preview_seconds": round(t_preview, 2),
               "photo_pixels_on_surface": int(pixels), **charts,
               "texels_covered_fraction": round(len(flat) / size ** 2, 4),
               "unseen_face_area_fraction": round(unseen_area, 4),
               "exposure_gains": [round(float(g), 4) for g in gains],
               "unwrap_seconds": round(t_unwrap, 2), "bake_seconds": round(t_bake, 2)}
    if unseen_area > 0.05:
        log(f"[mesh] {100 * unseen_area:.1f} % of the surface is seen by no photo: its texture is filled in from "
            "the seen neighbours")

    # the judged atlas: training views only, same UVs
    by_name = {v.name: i for i, v in enumerate(views)}
    held = [by_name[n] for n in held_names if n in by_name]
    if cfg.judge and held:
        t1 = time.perf_counter()
        train = [i for i in range(len(views)) if i not in held]
        c, s, _ = blend([samples[i] for i in train], len(flat), cfg.view_power, cfg.exposure_match)
        if field_colour is not None:  # the field saw the training photos only: its colours stand as they are
            c = np.where(field_ok[:, None], field_colour, c)
            s = s | field_ok
        judged, _ = atlas_image(c, s, flat, face_index, f, size, adjacency)
        judged = (np.clip(judged, 0, 1) * 255 + 0.5).astype(np.uint8).astype(np.float64) / 255.0
        photo_colours = vertex_colours(scene, origin, v_world, f, [views[i] for i in train], 0.5 * edge, cfg)
        rows = judge_views(scene, origin, [views[i] for i in held], f, colours, photo_colours, vt, ft, judged,
                           field_dir, out_dir / "textured" / "holdout")
        figures["holdout"] = rows
        for key in ("psnr_textured_db", "psnr_vertex_db", "psnr_vertex_photos_db", "psnr_field_db"):
            vals = [r[key] for r in rows if key in r]
            if vals:
                figures[key.replace("psnr_", "holdout_psnr_")] = round(float(np.mean(vals)), 3)
        figures["judge_seconds"] = round(time.perf_counter() - t1, 2)
    figures["seconds"] = round(time.perf_counter() - t0, 2)
    msg = (f"[mesh] textured copy: {size}x{size} atlas, {charts['charts']} charts, {figures['seconds']:.1f} s")
    if "holdout_psnr_textured_db" in figures:
        msg += (f"; held-out PSNR on the mesh's pixels: textured {figures['holdout_psnr_textured_db']:.2f} dB, "
                f"vertex colours from the same photos {figures['holdout_psnr_vertex_photos_db']:.2f} dB, "
                f"the fusion's vertex colours {figures['holdout_psnr_vertex_db']:.2f} dB")
        if "holdout_psnr_field_db" in figures:
            msg += f", field {figures['holdout_psnr_field_db']:.2f} dB"
    log(msg)
    return figures

