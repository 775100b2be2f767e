"""OUT/report.html: one self-contained page (images inlined) built from report.json and the artifacts."""
from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np


def _png_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _file_uri(path: Path, max_side: int = 480) -> str | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    s = max_side / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, (int(img.shape[1] * s), int(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    return _png_uri(buf.tobytes()) if ok else None


def _figure_uri(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return _png_uri(buf.getvalue())


def render_mesh_views(vertices: np.ndarray, triangles: np.ndarray, size: int = 320, views: int = 3) -> list[bytes]:
    """Shaded renderings of a mesh from a few viewpoints by ray casting (works headless, no OpenGL)."""
    import cv2
    import open3d as o3d

    from vision.geometry import look_at, pixel_centers, pixels_to_rays

    v = np.asarray(vertices, np.float64)
    centre = 0.5 * (v.min(0) + v.max(0))
    radius = 0.5 * float(np.linalg.norm(v.max(0) - v.min(0)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((v - centre).astype(np.float32)), o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    f = 0.5 * size / np.tan(np.radians(20))
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    out = []
    for i in range(views):
        az = 2 * np.pi * i / views + 0.6
        eye = 3.2 * radius * np.array([np.cos(az), np.sin(az), 0.7])
        c2w = look_at(eye, np.zeros(3))
        o, d = pixels_to_rays(pixel_centers(size, size), K, c2w)
        hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        t = hit["t_hit"].numpy()
        n = hit["primitive_normals"].numpy()
        light = -d + np.array([0, 0, 0.5])
        light /= np.linalg.norm(light, axis=1, keepdims=True)
        shade = np.abs((n * light).sum(1))
        img = np.where(np.isfinite(t), 40 + 200 * shade, 255).reshape(size, size).astype(np.uint8)
        ok, buf = cv2.imencode(".png", cv2.applyColorMap(img, cv2.COLORMAP_BONE))
        out.append(buf.tobytes())
    return out


def _mesh_beside_photos(ws: Path, vertices, triangles, colours, views: int = 3) -> str:
    """Figures of the mesh rendered from a few evenly spread cameras, each beside its photo."""
    import cv2

    cams = [c for c in mesh_cameras(ws) if c["photo"] is not None]
    if not cams:
        return ""
    figs = []
    for i in sorted(set(np.linspace(0, len(cams) - 1, min(views, len(cams))).round().astype(int))):
        c = cams[i]
        mesh_img = render_mesh_from_camera(vertices, triangles, colours, c["c2w"], c["K"], c["width"], c["height"])
        photo = cv2.imread(str(c["photo"]), cv2.IMREAD_COLOR)
        if photo is None:
            continue
        photo = cv2.resize(photo, (mesh_img.shape[1], mesh_img.shape[0]), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".png", np.hstack([mesh_img, photo]))
        if ok:
            figs.append(f'<figure><img src="{_png_uri(buf.tobytes())}" alt="mesh from {html.escape(c["photo"].name)}">'
                        f"<figcaption>{html.escape(c['photo'].name)}</figcaption></figure>")
    return "".join(figs)


def _table(rows: list[tuple], head: tuple | None = None) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in head) if head else ""
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{'<tr>' + h + '</tr>' if h else ''}{body}</table>"


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, (list, tuple)) and x and isinstance(x[0], float):
        return "[" + ", ".join(f"{v:.4g}" for v in x) + "]"
    return str(x)


VIEW_MAX_FACES = 40000
"""The 3-D view's mesh is decimated to this many faces (about 1 MB in the page)."""
VIEW_MAX_POINTS = 20000


def viewer_bundle() -> Path:
    """three.js and our viewer.js in one file, built at install (scripts/build-viewer.sh)."""
    import sys

    return Path(sys.prefix) / "pipeline-viewer" / "viewer.js"


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"), copy=False).tobytes()).decode("ascii")


def view_data(ws: Path, max_faces: int = VIEW_MAX_FACES) -> dict | None:
    """What the 3-D view shows, in the mesh file's frame and units: the mesh (decimated for the page),
    the sparse points and the cameras (from mesh/transforms.json)."""
    import open3d as o3d

    from vision.geometry import apply_transform

    m = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh.ply"))
    if len(m.triangles) == 0:
        return None
    if len(m.triangles) > max_faces:
        m = m.simplify_quadric_decimation(max_faces)
    v = np.asarray(m.vertices, np.float32)
    col = np.asarray(m.vertex_colors) if m.has_vertex_colors() else np.full((len(v), 3), 0.7)
    out = {"mesh": {"positions": _b64(v), "indices": _b64(np.asarray(m.triangles, np.uint32)),
                    "colors": _b64(np.clip(np.round(col * 255), 0, 255).astype(np.uint8))}}
    preview, atlas = ws / "mesh" / "textured" / "preview.npz", ws / "mesh" / "textured" / "preview_albedo.png"
    if preview.is_file() and atlas.is_file():  # the mesh stage's light textured copy (stages/mesh/texture.py)
        with np.load(preview) as p:
            out["mesh"] = {"positions": _b64(p["positions"].astype(np.float32)), "indices": _b64(p["indices"].astype(np.uint32)),
                           "uvs": _b64(p["uvs"].astype(np.float32)), "texture": _png_uri(atlas.read_bytes())}
    info = json.loads((ws / "mesh" / "mesh.json").read_text())
    pts_path, scene_path = ws / "rays" / "points.npy", ws / "rays" / "scene.json"
    if pts_path.is_file() and scene_path.is_file() and "output_from_world" in info:
        pts = np.load(pts_path).astype(np.float64)
        if len(pts):
            world = apply_transform(np.asarray(json.loads(scene_path.read_text())["world_from_norm"]), pts)
            pts = apply_transform(np.asarray(info["output_from_world"]), world)
            pts = pts[:: max(1, len(pts) // VIEW_MAX_POINTS)]
            out["points"] = _b64(pts.astype(np.float32))
    if (ws / "mesh" / "transforms.json").is_file():
        out["cameras"] = [{"c2w": c["c2w"].reshape(-1).tolist(), "fx": c["K"][0, 0], "fy": c["K"][1, 1], "cx": c["K"][0, 2],
                           "cy": c["K"][1, 2], "width": c["width"], "height": c["height"]} for c in mesh_cameras(ws)]
    return out


def mesh_cameras(ws: Path) -> list[dict]:
    """The cameras of mesh/transforms.json in the mesh's frame and units: OpenCV c2w, K, size, and the
    undistorted photo each one took (None where it is not there)."""
    tf = ws / "mesh" / "transforms.json"
    if not tf.is_file():
        return []
    t = json.loads(tf.read_text())
    cams = []
    for fr in t.get("frames", []):
        c2w = np.asarray(fr["transform_matrix"], np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL -> OpenCV axes
        k = {key: fr.get(key, t.get(key)) for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
        if None in k.values():
            continue
        photo = (tf.parent / str(fr.get("file_path", ""))).resolve()
        cams.append({"c2w": c2w, "K": np.array([[k["fl_x"], 0, k["cx"]], [0, k["fl_y"], k["cy"]], [0, 0, 1.0]]),
                     "width": int(k["w"]), "height": int(k["h"]), "photo": photo if photo.is_file() else None})
    return cams


def render_mesh_from_camera(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray | None, c2w: np.ndarray,
                            K: np.ndarray, width: int, height: int, max_side: int = 320) -> np.ndarray:
    """The mesh as one of the photos' cameras saw it (BGR uint8, at most ``max_side`` pixels a side):
    its vertex colours, lightly shaded, white where no face is hit. Put beside the photo, it shows at
    a glance whether the mesh is the object and where it is not."""
    import open3d as o3d

    from vision.geometry import pixel_centers, pixels_to_rays

    s = min(1.0, max_side / max(width, height))
    w, h = max(1, int(round(width * s))), max(1, int(round(height * s)))
    Ks = np.diag([w / width, h / height, 1.0]) @ np.asarray(K, np.float64)  # exact in the +0.5 pixel frame
    v = np.asarray(vertices, np.float64)
    origin = np.asarray(c2w, np.float64)[:3, 3]  # cast from the camera's centre: float32 keeps far scenes sharp
    scene = o3d.t.geometry.RaycastingScene()
    tri = np.asarray(triangles, np.int64)
    scene.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)), o3d.core.Tensor(tri.astype(np.uint32)))
    o, d = pixels_to_rays(pixel_centers(h, w), Ks, c2w)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o - origin, d], 1).astype(np.float32)))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    pid = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    uv = hit["primitive_uvs"].numpy()[ok]
    n = hit["primitive_normals"].numpy()[ok]
    rgb = np.full((h * w, 3), 255.0)
    if colours is None or len(colours) != len(v):
        base = np.full((len(pid), 3), 0.75)
    else:
        c = np.asarray(colours, np.float64)[tri[pid]]  # (M, 3 corners, rgb)
        base = (1 - uv.sum(1))[:, None] * c[:, 0] + uv[:, :1] * c[:, 1] + uv[:, 1:] * c[:, 2]
    shade = 0.55 + 0.45 * np.abs((n * d[ok]).sum(1))
    rgb[ok] = 255.0 * np.clip(base * shade[:, None], 0, 1)
    return rgb.reshape(h, w, 3)[..., ::-1].round().astype(np.uint8)


def viewer_html(ws: Path) -> str:
    """The turnable 3-D view, self-contained (data and three.js inline), or a line saying why not."""
    bundle = viewer_bundle()
    if not bundle.is_file():
        return ("<p><i>3-D view not available: the viewer bundle was not built at install "
                f"({html.escape(str(bundle))}; `make venv` builds it with npm).</i></p>")
    data = view_data(ws)
    if data is None:
        return ""
    payload = json.dumps(data).replace("</", "<\\/")
    controls = "".join(f'<label><input type=checkbox data-layer={k} checked> {k}</label> ' for k in ("points", "cameras"))
    return ("<h3>3-D view</h3><p style='font-size:12px'>drag: turn &middot; wheel: zoom &middot; right drag: move "
            f"&middot; {controls}</p><div class=view3d data-source=view3d-data style='width:100%;height:520px'></div>"
            f"<script type=application/json id=view3d-data>{payload}</script>"
            f"<script>{bundle.read_text()}</script>")


def cad_rows(mesh: dict) -> list[tuple]:
    """mesh.json's CAD figures as the page's rows: the decimated copy and its deviation, the files as a
    CAD program reads them, the STEP solid against the mesh, the planar regions snapped."""
    cad, units = mesh["cad"], mesh.get("units", "")
    step = cad.get("step", {})
    rows = [("mesh_cad faces", cad.get("faces")),
            ("deviation from the full mesh, max / mean", f"{_fmt(cad.get('deviation_max'))} / {_fmt(cad.get('deviation_mean'))} "
             f"{units} ({_fmt(100 * cad.get('deviation_max_rel_diagonal', float('nan')))} / "
             f"{_fmt(100 * cad.get('deviation_mean_rel_diagonal', float('nan')))} % of the diagonal)"),
            ("mesh_cad.stl a valid solid as read back", cad.get("stl_check", {}).get("valid_solid")),
            ("mesh.stl a valid solid as read back", mesh.get("stl_check", {}).get("valid_solid"))]
    if "skipped" in step or "error" in step:
        rows.append(("mesh.step", step.get("skipped") or f"not written: OpenCASCADE refused the mesh ({step['error']})"))
    else:
        planar = step.get("planar_faces", {})
        rows += [("mesh.step valid (OpenCASCADE)", step.get("valid")),
                 ("mesh.step faces", f"{step.get('faces')} ({planar.get('planes', 0)} planar regions as one face each"
                                     f"{'' if planar.get('kept', True) else ', not kept: written as triangles'}; "
                                     f"{step.get('triangles', cad.get('faces'))} triangles)"),
                 ("mesh.step volume / the mesh's", f"{_fmt(step.get('volume'))} / {_fmt(cad.get('volume'))} {units}³")]
    planes = mesh.get("cleanup", {}).get("planes")
    if planes:
        second = planes.get("second_pass", {})
        rows.append(("planar regions snapped (first / last pass)",
                     f"{len(planes.get('planes', []))} / {second.get('planes', '-')}"))
        rows += [(f"plane {i}: RMS before → after snapping, {units}",
                  f"{_fmt(p.get('rms_before'))} → {_fmt(p.get('rms_after', p.get('rms_after_snap')))}"
                  + (f" (moved {_fmt(p['from_points']['shift'])} onto {p['from_points']['points']} SfM points)"
                     if p.get("from_points") else "")
                  + (f" (placed by the photos: moved {_fmt(p['from_photos']['shift'])}, turned "
                     f"{p['from_photos']['turned_deg']:.2f} deg, NCC {p['from_photos']['ncc_before']:.3f} → "
                     f"{p['from_photos']['ncc_after']:.3f} over {p['from_photos']['pairs']} view pairs)"
                     if p.get("from_photos") and "shift" in p["from_photos"] else ""))
                 for i, p in enumerate(planes.get("planes", []))]
    return rows


def summary_html(ws: Path, report: dict) -> str:
    """The top of the page: what was made, how good it is, what to do next (pipeline/summary.py)."""
    from . import summary

    centres = centre = None
    cams_path = ws / "rays" / "cameras.json"
    box = (report.get("rays") or {}).get("aabb_world")
    if cams_path.is_file() and box:
        centres = [np.asarray(c["c2w_world"])[:3, 3] for c in json.loads(cams_path.read_text())]
        centre = np.mean(np.asarray(box, np.float64), 0)
    out = ""
    for title, rows in (("What was made", summary.made(report)), ("How good it is", summary.quality(report))):
        if rows:
            out += f"<h3>{title}</h3>" + _table(rows)
    tips = summary.advice(report, centres, centre)
    out += "<h3>What to do next</h3>" + ("<ul>" + "".join(f'<li data-advice="{k}">{html.escape(t)}</li>' for k, t in tips)
                                         + "</ul>" if tips else "<p>Nothing: no measured figure asks for more photos "
                                         "or settings.</p>")
    return '<section id="summary"><h2>Summary</h2>' + out + "</section>"


def texture_html(ws: Path, t: dict) -> str:
    """The textured copy: its files, atlas and cost, and the held-out photos' PSNR of the textured mesh
    beside the vertex colours and the field, with the renders."""
    if "skipped" in t:
        return f"<h3>Textured mesh</h3><p>Not made: {html.escape(str(t['skipped']))}. The vertex-coloured files are complete.</p>"
    rows = [("files", ", ".join(str(x) for x in t.get("files", {}).values())),
            ("atlas", f"{t['atlas_size']} x {t['atlas_size']} texels, {t['charts']} charts"),
            ("surface no photo sees (colour filled in from its neighbours)", f"{100 * t['unseen_face_area_fraction']:.1f} %"),
            ("seconds (unwrap, bake, judge)", f"{t['unwrap_seconds']:.1f}, {t['bake_seconds']:.1f}, {t.get('judge_seconds', 0):.1f}")]
    out = "<h3>Textured mesh</h3>" + _table(rows)
    held = t.get("holdout") or []
    if held:
        def db(r, k):
            return f"{r[k]:.2f}" if k in r else "-"

        out += ("<p>Held-out photos, PSNR in dB on the pixels the mesh covers. The atlas judged here is baked "
                "from the training photos alone; the vertex colours from the same photos are the fair "
                "comparison; the fused vertex colours are those of mesh.ply.</p>")
        out += _table([(r["name"], f"{100 * r['covered_fraction']:.0f} %", db(r, "psnr_textured_db"),
                        db(r, "psnr_vertex_photos_db"), db(r, "psnr_vertex_db"), db(r, "psnr_field_db")) for r in held],
                      ("photo", "covered", "textured", "vertex colours, same photos", "fused vertex colours", "field"))
        pics = sorted((ws / "mesh" / "textured" / "holdout").glob("*.png")) if (ws / "mesh" / "textured" / "holdout").is_dir() else []
        if pics:
            out += "<h4>Textured mesh | held-out photo</h4><div class=grid>" + "".join(
                f'<figure><img src="{_file_uri(p, 480)}" alt="{html.escape(p.name)}"><figcaption>'
                f"{html.escape(p.name)}</figcaption></figure>" for p in pics[:8]) + "</div>"
    return out


def mask_overlay(photo_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The photo with its mask: the background dimmed, the mask's edge drawn in green."""
    import cv2

    out = photo_bgr.astype(np.float32)
    obj = mask > 127
    out[~obj] *= 0.35
    edge = cv2.morphologyEx(obj.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out[edge] = (60, 220, 60)
    return np.clip(out, 0, 255).astype(np.uint8)


def masks_html(ws: Path, max_photos: int = 12) -> str:
    """The object masks over the photos, where they came from, and any photo whose automatic mask was
    dropped with its reason."""
    import cv2

    record_path = ws / "rays" / "rays.json"
    if not record_path.is_file():
        return ""
    rec = json.loads(record_path.read_text()).get("masks", {})
    source = rec.get("source", "none")
    if source == "none":
        why = rec.get("reason") or "the photos came without masks and rays.mask_source is not auto"
        return f"<h2>Object masks</h2><p>None: {html.escape(why)}.</p>"
    words = {"user": "the user's own masks", "auto": "made automatically (GrabCut seeded by the object box and the "
             "photos' confirmed depths, cut to the masks' visual hull)"}[source]
    out = f"<h2>Object masks</h2><p>{html.escape(words)}"
    if source == "auto":
        out += f", {rec.get('seconds', 0):.1f} s"
        if rec.get("support_plane"):
            out += (f"; the object stands on a plane holding {100 * rec['support_plane']['share_of_points']:.0f} % of "
                    "the photo-consistent points, made background")
    out += ".</p>"
    dropped = [v for v in rec.get("views", []) if v.get("dropped")]
    if dropped:
        out += "<p>Dropped (these photos take the other photos' visual hull instead):</p><ul>" + "".join(
            f"<li>{html.escape(v['name'])}: {html.escape(v['dropped'])}</li>" for v in dropped) + "</ul>"
    tiles = []
    for img_path in sorted((ws / "rays" / "images").glob("*.png"))[:max_photos]:
        mask_path = ws / "rays" / "masks" / img_path.name
        photo = cv2.imread(str(img_path))
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) if mask_path.is_file() else None
        if photo is None or mask is None:
            continue
        s = min(1.0, 240 / max(photo.shape[:2]))
        tile = cv2.resize(mask_overlay(photo, mask), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        ok, png = cv2.imencode(".png", tile)
        name = img_path.name[:-4]
        tiles.append(f'<figure><img src="{_png_uri(png.tobytes())}" alt="mask of {html.escape(name)}">'
                     f"<figcaption>{html.escape(name)}</figcaption></figure>")
    return out + "<div class=grid>" + "".join(tiles) + "</div>"


def write_report_html(workspace: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ws = Path(workspace)
    report = json.loads((ws / "report.json").read_text())
    parts = [f"<h1>Reconstruction report</h1><p>{html.escape(str(report.get('photos')))} &rarr; "
             f"{html.escape(str(report.get('workspace')))} &middot; status <b>{html.escape(report.get('status', '?'))}</b>"
             f" &middot; device {html.escape(str(report.get('device')))} &middot; {report.get('seconds_total', 0):.1f} s</p>",
             summary_html(ws, report)]

    # stage table
    # a cached stage shows what it cost when it was computed, and is marked cached
    rows = [(name, e.get("compute_seconds") if e.get("compute_seconds") is not None else e.get("seconds"),
             f"cached ({e.get('seconds', 0):.2f} s)" if e.get("cached") else ("failed" if e.get("failed") else "computed"),
             e.get("peak_rss_mb") or "-")
            for name, e in report.get("stages", {}).items()]
    parts.append("<h2>Stages</h2>" + _table(rows, ("stage", "seconds (when computed)", "this run", "peak MB")))

    # photos: registered / rejected
    sfm = report.get("sfm", {})
    if (ws / "sfm" / "images").is_dir():
        unreg = set(sfm.get("unregistered", []))
        thumbs = []
        for p in sorted((ws / "sfm" / "images").iterdir())[:48]:
            uri = _file_uri(p, 160)
            if uri:
                mark = "rejected" if p.name in unreg else "registered"
                thumbs.append(f'<figure class="{mark}"><img src="{uri}" alt="{html.escape(p.name)}">'
                              f"<figcaption>{html.escape(p.name)}: {mark}</figcaption></figure>")
        for s in sfm.get("skipped", []):
            thumbs.append(f'<figure class="rejected"><figcaption>{html.escape(str(s))}</figcaption></figure>')
        parts.append("<h2>Photos</h2><div class=grid>" + "".join(thumbs) + "</div>")
        keys = ("images_registered", "images_total", "reprojection_error_px", "points", "pose_source")
        rows = [(k, sfm.get(k)) for k in keys if k in sfm]
        refinement = sfm.get("refinement") or {}
        if refinement.get("keypoints"):  # stages/sfm/refine.py
            kp = refinement["keypoints"]
            rows += [("keypoints refined", f"{kp['refined']} of {kp['observations'] - kp['references']}"),
                     ("reprojection_error_px before refinement", refinement.get("reprojection_error_px_before"))]
        parts.append("<details><summary>SfM's figures</summary>" + _table(rows) + "</details>")

    # videos: the sharpness curve with the kept frames marked
    video_path = ws / "sfm" / "video.json"
    for v in (json.loads(video_path.read_text()).get("videos", []) if video_path.is_file() else []):
        t, s = np.asarray(v["time_s"]), np.asarray(v["sharpness"])
        fig, ax = plt.subplots(figsize=(7, 2.6))
        ax.plot(t, s, lw=0.8, c="0.4", label="sharpness (variance of the Laplacian)")
        k = np.asarray(v["kept_frames"], int)
        ax.scatter(t[k], s[k], c="tab:red", s=14, zorder=3, label=f"kept ({len(k)} of {v['frames']})")
        ax.set_xlabel("seconds into the clip")
        ax.legend(fontsize=8)
        parts.append(f"<h3>Video {html.escape(v['file'])}: {len(k)} of {v['frames']} frames kept</h3>"
                     f"<p>{v['sharp_frames']} sharp against their neighbours, {v.get('repeated_frames', 0)} repeats; "
                     f"the camera travelled {v['travel_widths']:.2f} frame widths in {v['duration_s']:.1f} s.</p>"
                     f'<img src="{_figure_uri(fig)}" alt="sharpness of {html.escape(v["file"])}">')

    # cameras and sparse points
    cams_path = ws / "rays" / "cameras.json"
    if cams_path.is_file():
        cams = json.loads(cams_path.read_text())
        fig = plt.figure(figsize=(5, 4))
        ax = fig.add_subplot(projection="3d")
        if (ws / "rays" / "points.npy").is_file():
            pts = np.load(ws / "rays" / "points.npy")
            pts = pts[:: max(1, len(pts) // 4000)]
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c="0.5")
        c = np.array([np.asarray(x["c2w"])[:3, 3] for x in cams])
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], c="tab:red", s=12)
        for x in cams:
            m = np.asarray(x["c2w"])
            e = m[:3, 3] + 0.3 * m[:3, 2]
            ax.plot([m[0, 3], e[0]], [m[1, 3], e[1]], [m[2, 3], e[2]], c="tab:red", lw=0.8)
        ax.set_title("cameras (red) and sparse points, normalised frame")
        parts.append(f'<h2>Cameras</h2><img src="{_figure_uri(fig)}" alt="cameras">')

    parts.append(masks_html(ws))

    # NeRF
    nerf = report.get("nerf")
    if nerf:
        keys = ("model", "steps", "max_steps", "train_seconds", "stopped_by", "converged", "stop_reason", "params",
                "param_mb", "samples_per_ray", "resolution", "sh_degree", "holdout_psnr_db", "holdout_ssim", "train_psnr_db", "device")
        parts.append("<h2>Radiance field</h2><details><summary>its settings and figures</summary>"
                     + _table([(k, nerf.get(k)) for k in keys if k in nerf]) + "</details>")
        parts.append("<ul>" + "".join(f"<li>{html.escape(d)}</li>" for d in nerf.get("decisions", [])) + "</ul>")
        curve_path = ws / "nerf" / "curve.json"
        if curve_path.is_file():
            curve = json.loads(curve_path.read_text())
            if curve:
                fig, ax = plt.subplots(figsize=(5, 3))
                ax.plot([c["seconds"] for c in curve], [c["holdout_psnr_db"] for c in curve], label="held out")
                ax.plot([c["seconds"] for c in curve], [c["train_psnr_db"] for c in curve], label="training batch")
                ax.set_xlabel("training seconds")
                ax.set_ylabel("PSNR (dB)")
                ax.legend()
                parts.append(f'<img src="{_figure_uri(fig)}" alt="training curve">')
        held = sorted((ws / "nerf" / "holdout").glob("*.png")) if (ws / "nerf" / "holdout").is_dir() else []
        if held:
            parts.append("<h3>Held-out views: rendered | photo</h3><div class=grid>" + "".join(
                f'<figure><img src="{_file_uri(p, 480)}" alt="{html.escape(p.name)}"><figcaption>'
                f"{html.escape(p.name)}</figcaption></figure>" for p in held[:8]) + "</div>")

    # depth previews
    prev = sorted((ws / "depth" / "preview").glob("*.png")) if (ws / "depth" / "preview").is_dir() else []
    if prev:
        parts.append("<h2>Depth | confidence</h2><div class=grid>" + "".join(
            f'<figure><img src="{_file_uri(p, 480)}" alt="{html.escape(p.name)}"><figcaption>{html.escape(p.name)}'
            "</figcaption></figure>" for p in prev[:6]) + "</div>")

    # mesh
    mesh = report.get("mesh")
    if mesh and (ws / "mesh" / "mesh.ply").is_file():
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh.ply"))
        if len(m.triangles):
            v, f = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
            imgs = "".join(f'<img src="{_png_uri(b)}" alt="mesh view {i}">'
                           for i, b in enumerate(render_mesh_views(v, f)))
            parts.append(f"<h2>Mesh</h2><div class=grid>{imgs}</div>")
            seen = _mesh_beside_photos(ws, v, f, np.asarray(m.vertex_colors) if m.has_vertex_colors() else None)
            if seen:
                parts.append("<h3>The mesh from the photos' cameras: mesh | photo</h3><div class=grid>" + seen + "</div>")
            parts.append(viewer_html(ws))
        keys = ("units", "scale_source", "vertices", "faces", "watertight", "edge_manifold", "vertex_manifold",
                "components", "boundary_loops", "area", "volume", "bbox_size", "levelled_by")
        parts.append("<details><summary>the mesh's figures</summary>" + _table([(k, mesh.get(k)) for k in keys if k in mesh])
                     + "</details>")
        if mesh.get("texture"):
            parts.append(texture_html(ws, mesh["texture"]))
        if "cad" in mesh:
            parts.append("<h3>CAD deliverable</h3>" + _table(cad_rows(mesh)))
    parts.append("<details><summary>All figures (report.json)</summary><pre>"
                 + html.escape(json.dumps(report, indent=1, default=str)) + "</pre></details>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}table{border-collapse:collapse;"
             "margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}.grid{display:flex;"
             "flex-wrap:wrap;gap:6px}figure{margin:0;font-size:11px}.rejected{outline:3px solid #d33}"
             ".registered{outline:2px solid #3a3}")
    page = (f"<!doctype html><html><head><meta charset=utf-8><title>report</title><style>{style}</style></head>"
            f"<body>{''.join(parts)}</body></html>")
    out = ws / "report.html"
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(page)
    tmp.replace(out)
    return out
