"""The textured copy (stages/mesh/texture.py) on a cube photographed by known cameras: the atlas gives
back the photos' colours, its charts lie in [0, 1] without overlapping, the files open with their
texture in open3d, pymeshlab and trimesh, and the held-out figure ranks the texture over vertex colours."""
import json

import cv2
import numpy as np
import pytest

from stages.mesh.config import TextureConfig
from stages.mesh.texture import textured_export
from vision import texture as tex
from vision.geometry import look_at

FREQ = 4 * np.pi  # two periods across a cube face: finer than the vertices (a quarter face apart) resolve


def truth_colour(p):
    return 0.5 + 0.3 * np.sin(FREQ * p)


def cube(subdivisions: int = 3):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 2.0).translate((-1.0, -1.0, -1.0))
    m = m.subdivide_midpoint(subdivisions)
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)


def photograph(vertices, triangles, K, c2w, size):
    """The cube as a pinhole camera sees it: the truth colour where a ray hits, black elsewhere."""
    import open3d as o3d

    from vision.geometry import pixel_centers, pixels_to_rays

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    o, d = pixels_to_rays(pixel_centers(size, size), K, c2w)
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))["t_hit"].numpy()
    hit = np.isfinite(t)
    img = np.zeros((size * size, 3))
    img[hit] = truth_colour(o[hit] + t[hit, None] * d[hit])
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3)


def read_obj(path):
    v, vt, f, ft = [], [], [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            f.append([int(c.split("/")[0]) - 1 for c in parts[1:4]])
            ft.append([int(c.split("/")[1]) - 1 for c in parts[1:4]])
    return np.array(v), np.array(vt), np.array(f), np.array(ft)


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    root = tmp_path_factory.mktemp("texture")
    v, f = cube()
    size, focal = 240, 300.0
    K = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    eyes = [(4, 0, 0), (-4, 0, 0), (0, 4, 0), (0, -4, 0), (0, 0, 4), (0, 0, -4), (2.6, 2.2, 2.0)]
    ups = [(0, 0, 1)] * 4 + [(0, 1, 0)] * 2 + [(0, 0, 1)]
    (root / "rays" / "images").mkdir(parents=True)
    cams = []
    for i, (eye, up) in enumerate(zip(eyes, ups)):
        c2w = look_at(np.array(eye, float), np.zeros(3), up)
        name = f"view{i}.png"
        cv2.imwrite(str(root / "rays" / "images" / (name + ".png")), photograph(v, f, K, c2w, size)[..., ::-1])
        cams.append({"name": name, "K": K.tolist(), "c2w_world": c2w.tolist(), "width": size, "height": size})
    grey = np.full_like(v, 0.5)  # the fusion's vertex colours: the held-out figure must not depend on them
    figures = textured_export(root / "mesh", v, v * 10.0, f, grey, cams, root / "rays", ["view6.png"], None,
                              TextureConfig(texture_size=1024), 0.1, "units: test", log=lambda *_: None)
    return root, v, f, figures


def test_texture_reproduces_the_photos_on_faces_seen_head_on(textured):
    root, v, f, figures = textured
    vo, vt, fo, ft = read_obj(root / "mesh" / "textured" / "mesh.obj")
    np.testing.assert_array_equal(fo, f)  # the same vertices and faces as the untextured mesh
    np.testing.assert_allclose(vo, v * 10.0, rtol=1e-6)  # in the output frame
    atlas = cv2.imread(str(root / "mesh" / "textured" / "mesh_albedo.png"))[..., ::-1].astype(np.float64) / 255
    size = atlas.shape[0]
    assert figures["atlas_size"] == size
    face, bary = tex.rasterize_uv(vt[ft], size)
    points, _, flat = tex.texel_points(v, f, face, bary)
    # away from the cube's edges (where a photo pixel mixes two faces or the background)
    interior = (np.sort(np.abs(points), axis=1)[:, 1] < 0.9)
    got = atlas.reshape(-1, 3)[flat[interior]]
    want = truth_colour(points[interior])
    assert interior.sum() > 10000
    assert np.abs(got - want).max() <= 2.0 / 255


def test_charts_lie_in_the_unit_square_and_do_not_overlap(textured):
    root, _, _, _ = textured
    _, vt, _, ft = read_obj(root / "mesh" / "textured" / "mesh.obj")
    assert vt.min() >= 0.0 and vt.max() <= 1.0
    _, _, inside = tex.rasterize_uv(vt[ft], 2048, count_inside=True)
    assert inside.max() == 1


def test_held_out_view_ranks_texture_over_vertex_colours(textured):
    _, _, _, figures = textured
    (row,) = figures["holdout"]
    assert row["covered_fraction"] > 0.2
    # the pattern is finer than the vertices: per-vertex colour from the same photos cannot hold it
    assert row["psnr_textured_db"] > 30.0
    assert row["psnr_textured_db"] > row["psnr_vertex_photos_db"] + 6.0
    assert figures["unseen_face_area_fraction"] == 0.0
    np.testing.assert_allclose(figures["exposure_gains"], 1.0, atol=0.01)


def test_files_open_with_their_texture(textured):
    import open3d as o3d
    import pymeshlab as ml
    import trimesh

    d = textured[0] / "mesh" / "textured"
    m = o3d.io.read_triangle_mesh(str(d / "mesh.obj"), enable_post_processing=True)  # how open3d loads materials
    assert len(m.triangle_uvs) == 3 * len(m.triangles) and m.has_textures()
    assert np.asarray(m.textures[0]).shape[:2] == (textured[3]["atlas_size"],) * 2
    ms = ml.MeshSet()
    ms.load_new_mesh(str(d / "mesh.obj"))
    assert ms.current_mesh().has_wedge_tex_coord()
    assert ms.current_mesh().textures()  # the PNG named by the MTL was found
    glb = trimesh.load(d / "mesh.glb", force="mesh")
    image = glb.visual.material.baseColorTexture
    assert image is not None and image.size == (textured[3]["atlas_size"],) * 2
    # glTF is in metres: the output frame's units times 0.1 m
    np.testing.assert_allclose(glb.bounds, [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], atol=1e-5)


def test_texture_size_above_the_limit_is_refused_when_the_config_loads():
    from pipeline.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="texture_size 16384"):
        load_config("balanced", overrides=["mesh.texture.texture_size=16384"])
    assert load_config("balanced", overrides=["mesh.texture.texture_size=8192"]).mesh.texture.texture_size == 8192


def test_a_failed_unwrap_leaves_the_mesh_and_says_why(tmp_path, monkeypatch):
    import stages.mesh.texture as texture

    def fail(*_a, **_k):
        raise RuntimeError("no charts")

    monkeypatch.setattr(texture, "unwrap", fail)
    v, f = cube(1)
    (tmp_path / "rays" / "images").mkdir(parents=True)
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    c2w = look_at(np.array([4.0, 0, 0]), np.zeros(3), (0, 0, 1))
    cv2.imwrite(str(tmp_path / "rays" / "images" / "a.png.png"), np.zeros((64, 64, 3), np.uint8))
    said = []
    out = textured_export(tmp_path / "mesh", v, v, f, np.full_like(v, 0.5),
                          [{"name": "a.png", "K": K.tolist(), "c2w_world": c2w.tolist()}], tmp_path / "rays", [],
                          None, TextureConfig(), 1.0, "units: test", log=said.append)
    assert "no charts" in out["skipped"]
    assert any("vertex-coloured files are complete" in s for s in said)
    assert not (tmp_path / "mesh" / "textured").exists()
    json.dumps(out)


def test_the_field_seen_along_the_inward_normal_gives_the_surface_colour(posed_full_run):
    """mesh.texture.source=field's lookup on the sample's trained field: at the mesh's own vertices the
    field has a surface (opacity along the short ray) and its colour is the fused one (a wrong frame, a
    flipped normal or the background left in would miss both)."""
    import open3d as o3d

    from stages.mesh.texture import FIELD_MIN_OPACITY, field_colours
    from vision.geometry import apply_transform

    ws, _, report = posed_full_run
    m = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh.ply"))
    m.compute_vertex_normals()
    back = np.linalg.inv(np.asarray(report["mesh"]["output_from_world"]))
    v = apply_transform(back, np.asarray(m.vertices))
    n = np.asarray(m.vertex_normals) @ back[:3, :3].T
    pick = np.random.default_rng(0).choice(len(v), 4000, replace=False)
    colour, opacity = field_colours(ws / "nerf", ws / "rays", v[pick], n[pick])
    seen = opacity >= FIELD_MIN_OPACITY
    assert seen.mean() > 0.8, seen.mean()
    fused = np.asarray(m.vertex_colors)[pick]
    assert np.median(np.abs(colour[seen] - fused[seen])) < 0.06


def test_the_cad_copy_gets_an_atlas_of_its_own(posed_full_run, tmp_path):
    """mesh.target_faces: the decimated copy has new faces, so new UVs and its own atlas, beside its files."""
    import shutil

    import open3d as o3d

    from conftest import POSED_FULL_SETS, posed_full_inputs
    from pipeline.config import load_config
    from pipeline.runner import reconstruct

    ws = tmp_path / "ws"
    shutil.copytree(posed_full_run[0], ws)
    turntable = posed_full_run[1].image_dir.parent
    report = reconstruct(posed_full_inputs(turntable), ws,
                         load_config("tiny", overrides=POSED_FULL_SETS + ["mesh.target_faces=3000"]), log=lambda s: None)
    assert [n for n, e in report["stages"].items() if not e.get("cached")] == ["mesh"]
    cad = report["mesh"]["cad"]
    assert cad["texture"]["files"]["obj"] == "textured/mesh_cad.obj"
    obj = o3d.io.read_triangle_mesh(str(ws / "mesh" / "textured" / "mesh_cad.obj"), enable_post_processing=True)
    ply = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh_cad.ply"))
    assert len(obj.triangles) == len(ply.triangles) and obj.has_textures() and len(obj.triangle_uvs) == 3 * len(obj.triangles)
    # the same corners (open3d's OBJ reader gives each face its own three)
    got = np.unique(np.round(np.asarray(obj.vertices), 4), axis=0)
    want = np.unique(np.round(np.asarray(ply.vertices), 4), axis=0)
    assert len(got) == len(want) and np.abs(got - want).max() < 1e-3
