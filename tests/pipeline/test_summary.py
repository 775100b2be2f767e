"""The report's summary (pipeline/summary.py) on the sample's real report: each advice appears exactly
when its figure says so, and the page shows the summary first and the raw keys only collapsed."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from pipeline import summary


@pytest.fixture(scope="module")
def real(posed_full_run):
    ws, _, report = posed_full_run
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    centres = np.array([np.asarray(c["c2w_world"])[:3, 3] for c in cams])
    centre = np.mean(np.asarray(report["rays"]["aabb_world"]), 0)
    return ws, report, centres, centre


def keys(report, centres=None, centre=None):
    return [k for k, _ in summary.advice(report, centres, centre)]


def test_the_sample_needs_no_advice_but_its_unseen_underside(real):
    _, report, centres, centre = real
    # the sample: metric (true cameras), closed, one piece, every photo placed, bright, cameras all round
    assert report["mesh"]["watertight"] and report["mesh"]["components"] == 1
    got = keys(report, centres, centre)
    unseen = report["mesh"]["texture"]["unseen_face_area_fraction"]
    assert got == (["unseen"] if unseen > summary.UNSEEN_FRACTION else [])


def test_no_scale(real):
    _, report, _, _ = real
    r = copy.deepcopy(report)
    r["mesh"]["scale_source"] = "none"
    assert "no_scale" in keys(r) and "no_scale" not in keys(report)


def test_one_side(real):
    _, report, centres, centre = real
    spread = summary.camera_spread_deg(centres, centre)
    assert spread > summary.ONE_SIDE_DEG + 20  # a turntable ring, looking down: 137 deg apart at most
    # the three cameras nearest the first see it from one side
    d = np.linalg.norm(centres - centres[0], axis=1)
    near = centres[np.argsort(d)[:3]]
    assert summary.camera_spread_deg(near, centre) < summary.ONE_SIDE_DEG
    assert "one_side" in keys(report, near, centre) and "one_side" not in keys(report, centres, centre)


def test_unregistered(real):
    _, report, _, _ = real
    r = copy.deepcopy(report)
    r["sfm"]["unregistered"] = ["0003.png"]
    (line,) = [t for k, t in summary.advice(r) if k == "unregistered"]
    assert "1 of" in line and "0003.png" in line
    assert "unregistered" not in keys(report)


def test_dark(real):
    _, report, _, _ = real
    assert "dark" not in keys(report)
    r = copy.deepcopy(report)
    r["sfm"]["features_per_photo"]["contrast_normalised"] = True
    assert "dark" in keys(r)
    r = copy.deepcopy(report)
    r["nerf"]["exposure_gain"] = summary.DARK_GAIN * 1.5
    assert "dark" in keys(r)


def test_weak_field(real):
    _, report, _, _ = real
    assert report["nerf"]["holdout_psnr_db"] > summary.WEAK_FIELD_DB and "weak_field" not in keys(report)
    r = copy.deepcopy(report)
    r["nerf"]["holdout_psnr_db"] = summary.WEAK_FIELD_DB - 1
    assert "weak_field" in keys(r)


def test_open_and_pieces(real):
    _, report, _, _ = real
    r = copy.deepcopy(report)
    r["mesh"].update(watertight=False, boundary_loops=3, components=2)
    got = keys(r)
    assert "open" in got and "pieces" in got
    assert not {"open", "pieces"} & set(keys(report))


def test_unseen(real):
    _, report, _, _ = real
    r = copy.deepcopy(report)
    r["mesh"]["texture"]["unseen_face_area_fraction"] = summary.UNSEEN_FRACTION / 2
    assert "unseen" not in keys(r)
    r["mesh"]["texture"]["unseen_face_area_fraction"] = summary.UNSEEN_FRACTION * 2
    assert "unseen" in keys(r)


def test_made_and_quality_say_units_and_words(real):
    _, report, _, _ = real
    made = dict(summary.made(report))
    assert made["size"].count("mm") == 3 and made["closed (watertight)"] == "yes"
    assert made["frame"] == "the cameras given with --poses"
    q = dict(summary.quality(report))
    assert q["mesh error against the truth (Chamfer distance)"].endswith("% of the object's diagonal")
    assert any(v.endswith("dB") or "dB (" in v for v in q.values())


def test_the_page_puts_the_summary_first(real):
    from pipeline.report_html import write_report_html

    ws, _, _, _ = real
    page = write_report_html(ws).read_text()
    top = page.index('<section id="summary">')
    assert top < page.index("<h2>Stages</h2>")
    assert "What to do next" in page[top:]
    # raw keys only inside the collapsed block
    raw = page.index("<details><summary>All figures")
    assert "chamfer_rel_diagonal" not in page[:raw]
    assert "Textured mesh" in page


def test_the_depths_in_the_mesh_are_said_with_both_sources_figures(real):
    _, report, _, _ = real
    assert "depths in the mesh" not in dict(summary.quality(report))  # the sample's masks: the field's alone
    r = copy.deepcopy(report)
    r["depth"].update(merge_mvs="fill", held_out_evidence={
        "views": 2, "confirmed_fraction_field": 0.3078, "confirmed_fraction_mvs": 0.1909, "shared_fraction": 0.18,
        "agree_fraction": 0.869, "median_ncc_shared_field": 0.85, "median_ncc_shared_mvs": 0.84})
    line = dict(summary.quality(r))["depths in the mesh"]
    assert "30.8 %" in line and "19.1 %" in line and "87 %" in line and "the sweep's are fused" in line
