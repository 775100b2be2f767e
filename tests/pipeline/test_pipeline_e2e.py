"""The whole pipeline on the small synthetic sample: a CAD-ready mesh of the right size and shape."""
from __future__ import annotations

import json
import shutil

import numpy as np
import open3d as o3d
import pytest

from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct


def test_sample_ends_with_a_watertight_metric_mesh_close_to_the_truth(posed_full_run):
    ws, _, report = posed_full_run
    assert report["status"] == "ok" and list(report["stages"]) == ["sfm", "rays", "mvs", "nerf", "depth", "fuse", "mesh"]
    m = report["mesh"]
    for name in ("mesh.ply", "mesh.obj", "mesh.stl", "transforms.json"):
        assert (ws / "mesh" / name).is_file(), name
    assert m["units"] == "mm" and m["scale_source"] == "poses" and m["levelled_by"] == "marker plane"
    assert m["watertight"] and m["components"] == 1
    err = m["error"]
    # measured (tiny preset, 14 training views of 320x240): Chamfer 0.49-0.54 % of the diagonal, F-score 0.87-0.89 at 1 %
    # (before the photometric refinement and the closing onto the ground: 1.34 % and 0.76)
    assert err["chamfer_rel_diagonal"] < 0.008, err
    # the cross-view consistency check is the plane sweep's: on the field's depths it cost completeness
    # (Chamfer 0.50 -> 0.93 %)
    assert report["depth"]["consistency_min_views"] == 0
    assert err["fscore"] > 0.8, err
    assert err["metric_scale_error_rel"] < 0.01
    # the through-hole stays one, closed onto the ground with the rest of the underside
    assert m["cleanup"]["ground"]["ground_loops"] == 1 and m["cleanup"]["ground"]["through_loops"] == 1, m["cleanup"]
    # the object is 120 x 90 x 45 mm; levelled on the marker plane its box is axis-aligned. Measured:
    # 125 x 95 x 49 mm (a few outliers on the sides and the top)
    size = np.sort(m["bbox_size"])[::-1] / [120, 90, 45]
    assert np.all(size > 0.97) and np.all(size < 1.15), size
    assert m["bbox_min"][2] > -3.0  # the base sits on z = 0 (mm)
    # 120 x 90 x 45 less the 50 x 35 hole: 407 250 mm^3 (measured 426 000-426 900: 4.6-4.8 % over)
    assert abs(m["volume"] / 407250 - 1) < 0.1, m["volume"]


def test_with_poses_the_files_stay_in_the_cameras_frame(posed_full_run, turntable):
    """--poses in metres: mesh.ply in mm is the truth's frame after the unit change alone. Its Chamfer
    against the truth mesh taken that way equals the figure the evaluation gets after aligning."""
    from pipeline.evaluate import load_geometry, mesh_errors
    from vision.cameras import load_transforms_json

    ws, _, report = posed_full_run
    m = report["mesh"]
    assert m["frame"] == "input"
    np.testing.assert_allclose(m["output_from_world"], np.diag([1000.0, 1000.0, 1000.0, 1.0]), atol=1e-12)
    v, f = load_geometry(ws / "mesh" / "mesh.ply")
    ref_v, ref_f = load_geometry(turntable / "ground_truth.ply")
    frames = load_transforms_json(turntable / "transforms.json")
    views = [{"K": fr.K, "c2w": fr.c2w, "width": fr.width, "height": fr.height} for fr in frames]
    direct = mesh_errors(v / 1000.0, f, ref_v, ref_f, cameras=views)
    diag = float(np.linalg.norm(np.ptp(ref_v, axis=0)))
    assert abs(direct["chamfer"] - m["error"]["chamfer"]) <= 1e-4 * diag, (direct["chamfer"], m["error"]["chamfer"])
    # and the textured copy is in the same frame
    obj = (ws / "mesh" / "textured" / "mesh.obj").read_text().splitlines()
    tv = np.array([[float(x) for x in line.split()[1:4]] for line in obj if line.startswith("v ")])
    np.testing.assert_allclose(tv, v, atol=1e-4)


def test_input_frame_without_poses_is_refused_before_any_stage(turntable, tmp_path):
    from pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="mesh.frame=input"):
        reconstruct(RunInputs(image_dir=turntable / "images"), tmp_path / "ws",
                    load_config("tiny", overrides=["mesh.frame=input"]), log=lambda s: None)
    assert not (tmp_path / "ws" / "sfm").exists()


def test_exported_files_reload_with_the_same_counts(posed_full_run):
    import pymeshlab as ml

    ws, _, report = posed_full_run
    faces = report["mesh"]["faces"]
    for name in ("mesh.ply", "mesh.obj", "mesh.stl"):
        mesh = o3d.io.read_triangle_mesh(str(ws / "mesh" / name))
        ms = ml.MeshSet()
        ms.load_new_mesh(str(ws / "mesh" / name))
        if name == "mesh.stl":
            # STL has float32 corners and no shared vertices: MeshLab's reader merges equal corners
            # and drops the (measured: 2 in 60k) sliver faces that collapse at that precision
            assert len(mesh.triangles) == faces
            assert faces - 10 <= ms.current_mesh().face_number() <= faces
        else:
            assert len(mesh.triangles) == faces == ms.current_mesh().face_number(), name
    ply = o3d.io.read_triangle_mesh(str(ws / "mesh" / "mesh.ply"))
    assert len(ply.vertices) == report["mesh"]["vertices"] and ply.has_vertex_colors()
    frames = json.loads((ws / "mesh" / "transforms.json").read_text())["frames"]
    assert len(frames) == 16 and all((ws / "mesh" / f["file_path"]).is_file() for f in frames)


def test_depth_maps_and_previews_are_written(posed_full_run):
    ws, _, report = posed_full_run
    views = json.loads((ws / "depth" / "views.json").read_text())["views"]
    assert len(views) == report["nerf"]["train_views"]
    with np.load(ws / "depth" / f"{views[0]['name']}.npz") as z:
        d = z["z_depth"]
        assert d.dtype == np.float32 and np.isfinite(d).all() and (d > 0).mean() > 0.05
        assert set(z.files) >= {"z_depth", "confidence", "ray_depth_median", "ray_depth_expected", "rgb"}
    assert (ws / "depth" / "preview" / f"{views[0]['name']}.png").is_file()


def test_a_changed_fusion_setting_reruns_only_fuse_and_mesh(posed_full_run, tmp_path):
    # a copy: the shared workspace stays as the fixture made it for the tests that read it
    ws = tmp_path / "ws"
    shutil.copytree(posed_full_run[0], ws)
    run = posed_full_run[1]
    cfg = load_config("tiny", overrides=["mesh.marker_size_mm=50", "fuse.truncation_voxels=5"])
    report = reconstruct(run, ws, cfg, log=lambda s: None)
    cached = {k: v["cached"] for k, v in report["stages"].items()}
    assert cached == {"sfm": True, "rays": True, "mvs": True, "nerf": True, "depth": True, "fuse": False, "mesh": False}
    assert report["fuse"]["truncation_voxels"] == 5.0


@pytest.mark.slow
def test_aruco_scale_without_poses(turntable, turntable_run, tmp_path):
    """SfM poses (arbitrary scale): the markers make the mesh metric within 2 %."""
    ws = tmp_path / "ws"
    shutil.copytree(turntable_run[0], ws)
    run = RunInputs(image_dir=turntable / "images", mask_dir=turntable / "masks", truth=turntable / "transforms.json",
                    truth_mesh=turntable / "ground_truth.ply")
    report = reconstruct(run, ws, load_config("tiny", overrides=["mesh.marker_size_mm=50"]), log=lambda s: None)
    m = report["mesh"]
    assert m["scale_source"] == "aruco" and m["units"] == "mm"
    assert m["error"]["metric_scale_error_rel"] < 0.02, m["error"]
    size = np.sort(m["bbox_size"])[::-1] / [120, 90, 45]
    assert np.all(size > 0.95) and np.all(size < 1.3), size
    ground = m["ground_from_points"]  # the marker plane refitted to the SfM points on the textured ground
    assert isinstance(ground, dict) and ground["points"] >= 100 and ground["tilt_deg"] < 3.0, ground


def _finite(obj, where=""):
    import math

    if isinstance(obj, float):
        assert math.isfinite(obj), where
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite(v, f"{where}[{i}]")


def test_report_schema_every_stage_has_finite_figures(posed_full_run):
    ws, _, _ = posed_full_run
    report = json.loads((ws / "report.json").read_text())
    assert report["status"] == "ok"
    for name, entry in report["stages"].items():
        assert {"seconds", "cached", "peak_rss_mb"} <= set(entry), name
        assert name in report and isinstance(report[name], dict), name
    _finite(report)
    for key in ("holdout_psnr_db", "holdout_ssim", "steps", "params", "train_seconds"):
        assert key in report["nerf"], key
    for key in ("vertices", "faces", "watertight", "units", "scale_source"):
        assert key in report["mesh"], key


def test_report_page_has_every_section_and_no_missing_image(posed_full_run, tmp_path):
    import base64
    import re
    import shutil as sh
    import subprocess

    ws, _, _ = posed_full_run
    page = (ws / "report.html").read_text()
    for section in ("Stages", "Photos", "Cameras", "Radiance field", "Held-out views", "Depth", "Mesh",
                    "The mesh from the photos' cameras"):
        assert f"<h2>{section}" in page or f"<h3>{section}" in page, section
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert len(srcs) >= 16 + 5
    for s in srcs:  # inline PNGs only: the page is one self-contained file
        assert s.startswith("data:image/png;base64,")
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    browser = sh.which("chromium") or sh.which("chromium-browser")
    if browser is None:
        pytest.skip("headless Chromium not installed (Debian package chromium); the inline images were checked")
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", "<script>window.addEventListener('load',()=>{document.title='broken:'+"
                                  "[...document.images].filter(i=>!i.complete||i.naturalWidth==0).length+'/'+"
                                  "document.images.length})</script></body>"))
    out = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom",
                          probe.as_uri()], capture_output=True, text=True, timeout=120)
    title = re.search(r"<title>(.*?)</title>", out.stdout)
    assert title and title.group(1) == f"broken:0/{len(srcs)}", (title and title.group(1), out.stderr[-500:])




def test_the_exported_stl_is_a_valid_solid_as_a_cad_program_reads_it(posed_full_run):
    """mesh.stl re-read (float32 corners, vertices merged by position): closed, no non-manifold edge
    or vertex, no pair of crossing faces; and the report says what the file says."""
    from stages.mesh.export import stl_check

    ws, _, report = posed_full_run
    check = stl_check(ws / "mesh" / "mesh.stl")
    assert check["valid_solid"], check
    assert check["closed"] and check["edge_manifold"] and check["vertex_manifold"]
    assert check["self_intersecting_faces"] == 0
    assert report["mesh"]["stl_check"] == check

def test_cad_run_reports_its_step_solid_and_planes_on_the_page(posed_full_run, tmp_path):
    """`--cad`'s settings on the sample (from the cached depth maps, 3 000 faces for speed): the STEP
    solid is valid, of the CAD mesh's volume (0.5 %), with its planar regions one face each (fewer faces
    than triangles), and the page's CAD table gives those figures as mesh.json has them."""
    import html

    from conftest import POSED_FULL_SETS

    from pipeline.__main__ import cad_sets
    from pipeline.report_html import write_report_html
    from stages.mesh import cad as step

    if not step.available():
        pytest.skip("cadquery-ocp (OpenCASCADE) is not installed")
    src, run, _ = posed_full_run
    ws = tmp_path / "ws"
    shutil.copytree(src, ws)
    cfg = load_config("tiny", overrides=cad_sets(POSED_FULL_SETS + ["mesh.target_faces=3000"]))
    report = reconstruct(run, ws, cfg, log=lambda s: None)
    assert report["stages"]["depth"]["cached"] and not report["stages"]["mesh"]["cached"]  # (another test may change fuse)
    cad = json.loads((ws / "mesh" / "mesh.json").read_text())["cad"]
    st = cad["step"]
    assert st["valid"] and (ws / "mesh" / "mesh.step").exists()
    assert st["volume"] == pytest.approx(cad["volume"], rel=5e-3)
    assert st["planar_faces"]["kept"] and st["planar_faces"]["planes"] >= 1 and st["faces"] < st["triangles"]
    page = html.unescape(write_report_html(ws).read_text())
    assert "<h3>CAD deliverable" in page
    assert f"<td>{st['faces']} ({st['planar_faces']['planes']} planar regions as one face each; {st['triangles']} triangles)</td>" in page
    assert "<td>mesh.step valid (OpenCASCADE)</td><td>True</td>" in page


def test_report_3d_view_draws_the_mesh_in_headless_chromium(posed_full_run, tmp_path):
    """The report's turnable view (three.js, inlined): the page needs no network, its canvas draws the
    mesh (pixels unlike the background) with its texture (coloured pixels, where an untextured white
    material under white light draws only greys), and nothing reaches the console as an error."""
    import re
    import shutil as sh
    import subprocess

    from pipeline.report_html import viewer_bundle

    ws, _, _ = posed_full_run
    page = (ws / "report.html").read_text()
    if not viewer_bundle().is_file():
        pytest.skip(f"the viewer bundle was not built ({viewer_bundle()}): `make venv` builds it with npm")
    assert "<h3>3-D view" in page and 'class=view3d' in page
    assert not re.search(r'<script[^>]+src=|https?://[^"\s]*\.js', page)  # everything inline
    browser = sh.which("chromium") or sh.which("chromium-browser")
    if browser is None:
        pytest.skip("headless Chromium not installed (Debian package chromium)")
    probe = tmp_path / "probe.html"
    catch = ("<script>window.__errs=[];addEventListener('error',e=>__errs.push(String(e.message)));"
             "const __ce=console.error;console.error=(...a)=>{__errs.push(a.join(' '));__ce(...a)};"
             "addEventListener('load',()=>setTimeout(()=>{const v=document.querySelector('.view3d');"
             "document.title='drawn:'+(v&&v.dataset.drawnPixels)+';coloured:'+(v&&v.dataset.colouredPixels)+';textured:'"
             "+(v&&v.dataset.textured)+';errors:'+__errs.length+':'+__errs.join('|')},300))"
             "</script>")
    probe.write_text(page.replace("<body>", "<body>" + catch, 1))
    out = subprocess.run([browser, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                          "--disable-quic", "--no-first-run", "--disable-background-networking",
                          "--disable-component-update", "--disable-sync", "--window-size=1100,900",
                          f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom",
                          probe.as_uri()], capture_output=True, text=True, timeout=180)
    title = re.search(r"<title>drawn:(\d+);coloured:(\d+);textured:(\d);errors:(\d+):(.*?)</title>", out.stdout)
    assert title, out.stderr[-800:]
    drawn, coloured, textured, errors = (int(title.group(k)) for k in (1, 2, 3, 4))
    assert errors == 0, title.group(5)
    assert drawn > 0.05 * 1100 * 520, drawn  # the mesh fills a fair part of the 520 px high canvas
    assert textured == 1
    assert coloured > 0.2 * drawn, (coloured, drawn)

# ~150 s on 2 cores, a tenth of `make test`: `make test-all` runs it, and `make bench-suite` measures all
# eight robovision captures at the balanced preset
@pytest.mark.slow
def test_robovision_mesh_against_its_reference_cloud(tmp_path):
    """The real object with its calibrated cameras (metres) as --poses: the exported mesh, mapped back to
    the cameras' frame, against the PMVS reference cloud (metres; the mesh cropped to the cloud's box).
    The bounds are what is measured (completeness median 1.29 mm, Chamfer 3.01 mm, accuracy median
    3.83 mm on a 60 mm diagonal, 2026-12-13) with margin; the target is 1 mm completeness. Until the
    photos' alpha (valid pixels of the undistortion) stopped being read as an object mask, this
    measured 11.6 mm / 16.4 mm; while the black padding it marks (1.7-2 % of each photo) was still
    trained on, 1.33 mm / 3.02 mm / 3.9 mm."""
    from vision.cameras import write_transforms_json
    from scenes.datasets import load_robovision
    from tests.conftest import shared_set

    folder = shared_set("robovision_mvs_2016_10_25__12_12_50")
    poses = tmp_path / "transforms.json"
    write_transforms_json(poses, load_robovision(folder), prefix="")
    run = RunInputs(image_dir=folder / "undistorted_images", poses=poses, truth=poses,
                    truth_mesh=folder / "reference.ply")
    cfg = load_config("tiny", overrides=["rays.downscale=4", "nerf.max_resolution=96", "nerf.max_steps=600"])
    report = reconstruct(run, tmp_path / "ws", cfg, log=lambda s: None)
    m, err = report["mesh"], report["mesh"]["error"]
    print(json.dumps({k: err[k] for k in ("accuracy_median", "completeness_median", "chamfer", "fscore",
                                          "threshold", "reference_diagonal")}))
    assert m["units"] in ("mm", "m") and m["scale_source"] == "poses" and m["watertight"]
    from stages.mesh.export import stl_check

    check = stl_check(tmp_path / "ws" / "mesh" / "mesh.stl")
    assert check["valid_solid"] and check["self_intersecting_faces"] == 0, check
    assert err["completeness_median"] < ROBO_COMPLETENESS_MEDIAN_M
    assert err["accuracy_median"] < ROBO_ACCURACY_MEDIAN_M
    assert err["chamfer"] < ROBO_CHAMFER_M
    assert err["mesh_outside_crop_fraction"] < 0.2


ROBO_COMPLETENESS_MEDIAN_M = 0.002  # measured 1.29 mm
ROBO_ACCURACY_MEDIAN_M = 0.006  # measured 3.83 mm
ROBO_CHAMFER_M = 0.0045  # measured 3.01 mm
