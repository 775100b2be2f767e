"""Scenes where SfM struggles: each gives a correct result, a partial result that lists the photos it
left out, or a clear error; never a wrong model reported as good. (The textureless scene is in
test_sfm.py: no pairs → an error that says the surfaces look textureless.)"""
import shutil

import pytest

from pipeline.config import load_config
from pipeline.runner import RunInputs, StageError, reconstruct
from scenes.synth import render_scene
from tests.conftest import small_options


def _sfm(image_dir, ws, **kw):
    return reconstruct(RunInputs(image_dir=image_dir, **kw), ws, load_config("tiny"), until="sfm",
                       log=lambda s: None)


def _render(tmp_path, name, scene="turntable", **kw):
    return render_scene(scene, tmp_path / name, small_options(**kw), progress=False)


def test_repeated_texture_is_registered_correctly_or_refused(tmp_path):
    """A checker repeated every centimetre on the object and the ground, no markers: matches are
    ambiguous. Whatever SfM keeps must agree with the true cameras."""
    scene = _render(tmp_path, "stripes", texture="stripes", marker=False)
    try:
        report = _sfm(scene / "images", tmp_path / "ws", truth=scene / "transforms.json")
    except StageError as e:
        assert "photos" in str(e) and "Try" in str(e)
        return
    pe = report["sfm"]["pose_error"]
    registered = report["sfm"]["images_registered"]
    assert registered >= 8
    assert pe["images_compared"] == registered
    # a model folded by the repetition would be off by tens of degrees for the photos it misplaced
    assert pe["rotation_error_deg_max"] < 2.0 and pe["center_error_rel_median"] < 0.02


# pure rotation in make test-all (15 s), the tiny baseline in make test
@pytest.mark.parametrize("baseline_m", [pytest.param(0.0, marks=pytest.mark.slow), 0.004])
def test_pure_rotation_and_tiny_baseline_are_refused(tmp_path, baseline_m):
    """Cameras that turn in place (or move 1 % of their distance) cannot triangulate depth: the stage
    must stop with an error about the baseline, not hand a flat or folded model to the NeRF."""
    scene = _render(tmp_path, "rot", rig="rotation", baseline_m=baseline_m, views=12)
    with pytest.raises(StageError, match=r"baseline|rotated in place") as e:
        _sfm(scene / "images", tmp_path / "ws")
    assert "Try" in str(e.value) or "walking around" in str(e.value)


def test_only_two_overlapping_views_is_a_clear_error(tmp_path):
    a = _render(tmp_path, "a", views=16)
    b = _render(tmp_path, "b", scene="thin", views=8, seed=5, marker=False, width=320, height=240)
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in ("0000.jpg", "0001.jpg"):
        shutil.copy(a / "images" / n, photos / f"obj_{n}")
    for n in ("0000.jpg", "0004.jpg"):  # the thin stand from opposite sides: nothing in common
        shutil.copy(b / "images" / n, photos / f"stand_{n}")
    with pytest.raises(StageError, match=r"(registered only \d of 4|could not build a model|no image pairs)"):
        _sfm(photos, tmp_path / "ws")


@pytest.mark.slow  # 15-30 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_two_unrelated_scenes_keep_one_and_list_the_others(tmp_path):
    a = _render(tmp_path, "a", views=16)
    b = _render(tmp_path, "b", scene="thin", views=8, seed=5, marker=False)
    photos = tmp_path / "photos"
    photos.mkdir()
    for f in (a / "images").iterdir():
        shutil.copy(f, photos / f"frame_{f.name}")
    for f in (b / "images").iterdir():
        shutil.copy(f, photos / f"stand_{f.name}")
    report = _sfm(photos, tmp_path / "ws")
    s = report["sfm"]
    unreg = set(s["unregistered"])
    # the larger scene is kept, every photo of the other is named as left out
    assert s["images_registered"] == 16
    assert unreg == {f"stand_{f.name}" for f in (b / "images").iterdir()}
    assert s["models_found"] == 1 or any("separate models" in n for n in s["notes"])


def test_all_points_on_a_plane_is_reported(tmp_path):
    scene = _render(tmp_path, "flat", scene="flat", views=12)
    report = _sfm(scene / "images", tmp_path / "ws", truth=scene / "transforms.json")
    s = report["sfm"]
    assert s["planar_ratio"] < 0.01
    assert any("one plane" in n for n in s["notes"])
    # the flat scene still registers, but worse than the turntable (measured: 10 of 12 photos, median
    # 1.55 deg against 0.05): exactly why the user is warned rather than told all is well
    assert s["images_registered"] >= 8 and len(s["unregistered"]) == 12 - s["images_registered"]
    assert s["pose_error"]["rotation_error_deg_median"] < 5.0


def test_turntable_is_neither_planar_nor_short_of_baseline(turntable_run):
    _, report = turntable_run
    s = report["sfm"]
    assert s["planar_ratio"] > 0.02 and s["baseline_ratio"] > 0.5
    assert not any("one plane" in n for n in s["notes"])
