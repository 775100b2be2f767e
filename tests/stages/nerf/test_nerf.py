"""Stage `nerf` on the small synthetic turntable: held-out quality, true depth, repeatability, faults."""
from __future__ import annotations

import dataclasses
import json
import shutil
import time

import numpy as np
import pytest
import torch

from pipeline.config import load_config
from pipeline.runner import RunInputs, StageError, reconstruct


def _inputs(turntable, **kw):
    return RunInputs(image_dir=turntable / "images", mask_dir=turntable / "masks",
                     poses=turntable / "transforms.json", **kw)


@pytest.fixture(scope="module")
def nerf_run(turntable, turntable_posed_run, tmp_path_factory):
    """The tiny preset through `nerf` (a copy of the posed `rays` workspace, so sfm and rays are cached)."""
    ws0, _ = turntable_posed_run
    ws = tmp_path_factory.mktemp("ws_nerf")
    shutil.copytree(ws0, ws, dirs_exist_ok=True)
    logs = []
    report = reconstruct(_inputs(turntable), ws, load_config("tiny"), until="nerf", log=logs.append)
    return ws, report, logs


def test_short_training_reaches_the_held_out_psnr(nerf_run):
    ws, report, logs = nerf_run
    assert report["stages"]["sfm"]["cached"] and report["stages"]["rays"]["cached"]
    f = report["nerf"]
    # measured on this machine: 25.7-26.5 dB held out (train views 31-34 dB) after 400 steps, ~40 s
    assert f["holdout_views"] == 2 and f["train_views"] == 14
    assert f["holdout_psnr_db"] > 23.0, f
    assert f["holdout_ssim"] > 0.85, f
    assert f["train_psnr_db"] > f["holdout_psnr_db"] - 1.0
    assert f["steps"] > 50 and f["params"] > 10_000 and 0 < f["samples_per_ray"] < 200
    assert f["nonfinite_steps"] == 0
    # every capacity decision is in the figures and was logged
    assert any("grid resolution" in d for d in f["decisions"])
    assert any("grid resolution" in line for line in logs)
    assert f["capacity"]["resolution_limited_by"] in ("pixel footprint", "max_resolution", "memory budget")
    for name in json.loads((ws / "nerf" / "split.json").read_text())["holdout"]:
        png = ws / "nerf" / "holdout" / f"{name.rsplit('.', 1)[0]}.png"
        assert png.is_file(), png
    curve = json.loads((ws / "nerf" / "curve.json").read_text())
    assert curve and all(np.isfinite(c["holdout_psnr_db"]) for c in curve)
    assert curve[-1]["holdout_psnr_db"] > curve[0]["holdout_psnr_db"] + 2


def test_rendered_depth_matches_the_true_depth(nerf_run, turntable):
    import open3d as o3d

    from pipeline.evaluate import raycast_depth
    from stages.nerf.model import load_model
    from stages.nerf.data import load_views
    from stages.nerf.model import render_views

    ws, report, _ = nerf_run
    model, spec = load_model(ws / "nerf")
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    held = json.loads((ws / "nerf" / "split.json").read_text())["holdout"]
    views = load_views(ws / "rays", cams, held, "cpu", True)
    out = render_views(model, views, torch.tensor(spec["background"]), want_depth=True)
    gt = o3d.io.read_triangle_mesh(str(turntable / "ground_truth.ply"))
    M = np.asarray(scene["norm_from_world"])
    v = np.asarray(gt.vertices) @ M[:3, :3].T + M[:3, 3]
    diag = float(np.linalg.norm(np.subtract(*scene["aabb_norm"])))
    by_name = {c["name"]: c for c in cams}
    for name, r in zip(held, out):
        c = by_name[name]
        truth = raycast_depth(v, np.asarray(gt.triangles), np.asarray(c["K"]), np.asarray(c["c2w"]),
                              c["height"], c["width"])
        opacity = r["opacity"].numpy()
        both = np.isfinite(truth) & (opacity > 0.5)
        # the object covers the view's centre; the field must see it where the truth does
        assert both.sum() > 0.9 * np.isfinite(truth).sum()
        for key in ("depth_median", "depth_expected"):
            err = np.abs(r[key].numpy()[both] - truth[both])
            # measured: median 0.8-1.3 %, 75th percentile 1.7-2.6 % of the box diagonal; the tail is the
            # frame's hole, which 400 steps on 14 views do not carve out fully
            assert np.median(err) < 0.02 * diag, (name, key, np.median(err) / diag)
            assert np.percentile(err, 75) < 0.04 * diag, (name, key, np.percentile(err, 75) / diag)
        # and it leaves empty space empty
        assert np.mean(opacity[~np.isfinite(truth)] < 0.5) > 0.95


def test_training_probe_on_every_sth_pixel_is_the_full_render_subsampled(nerf_run):
    """nerf.train_probe_max_pixels: a large view is scored on every s-th row and column; those pixels are
    exactly the full render's, and their PSNR estimates the whole view's."""
    from stages.nerf.model import load_model
    from stages.nerf.data import load_views
    from stages.nerf.evaluate import evaluate_views
    from stages.nerf.model import probe_stride, render_views

    ws, _, _ = nerf_run
    model, spec = load_model(ws / "nerf")
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    views = load_views(ws / "rays", cams, [cams[1]["name"]], "cpu", True)
    bg = torch.tensor(spec["background"])
    H, W = views.sizes[0]
    full = render_views(model, views, bg)[0]
    part = render_views(model, views, bg, stride=3)[0]
    assert part["rgb"].shape == (len(range(0, H, 3)), len(range(0, W, 3)), 3)
    torch.testing.assert_close(part["rgb"], full["rgb"][::3, ::3], atol=1e-6, rtol=0)
    thirds = len(range(0, H, 3)) * len(range(0, W, 3))  # what stride 3 renders
    assert probe_stride(H, W, 0) == 1 and probe_stride(H, W, H * W) == 1
    assert probe_stride(H, W, thirds) == 3 and probe_stride(H, W, thirds - 1) == 4
    whole = evaluate_views(model, views, bg)[0]
    sub = evaluate_views(model, views, bg, max_pixels=thirds)[0]
    assert "stride" not in whole and sub["stride"] == 3
    assert abs(sub["psnr_db"] - whole["psnr_db"]) < 0.5, (sub, whole)


# ------------------------------------------------------------------ trainer-level behaviour


def _small_cfg(**kw):
    base = dataclasses.replace(load_config("tiny").nerf, max_steps=40, time_budget_s=1e6, batch_rays=1024,
                               coarse_to_fine_levels=1, upsample_at=[], sh_check_at=[], eval_every=20,
                               eval_rays=2048, max_resolution=48)
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="module")
def views(turntable_posed_run):
    from stages.nerf.data import load_views
    from stages.rays.split import holdout_split

    ws, _ = turntable_posed_run
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    train_n, held_n = holdout_split([c["name"] for c in cams], 8)
    by = {c["name"]: c for c in cams}
    return (load_views(ws / "rays", cams, train_n, "cpu", True), load_views(ws / "rays", cams, held_n, "cpu", True),
            [by[n] for n in train_n], np.asarray(scene["aabb_norm"]))


def test_views_make_the_rays_stage_rays_and_colours_from_cameras_and_pixels(turntable_posed_run):
    """load_views keeps 8-bit pixels and cameras, not 49 bytes a ray: every column it makes on demand
    equals what the rays stage wrote (rays through the pixel centres) and what the old float bundle held."""
    from stages.nerf.data import load_views

    ws, _ = turntable_posed_run
    rays = ws / "rays"
    cams = json.loads((rays / "cameras.json").read_text())
    names = [cams[3]["name"], cams[0]["name"], cams[5]["name"]]  # out of order: offsets must follow
    by = {c["name"]: c for c in cams}
    o_all, d_all = np.load(rays / "rays_o.npy", mmap_mode="r"), np.load(rays / "rays_d.npy", mmap_mode="r")
    c_all, m_all = np.load(rays / "rgb.npy", mmap_mode="r"), np.load(rays / "mask.npy", mmap_mode="r")
    sl = [slice(by[n]["offset"], by[n]["offset"] + by[n]["width"] * by[n]["height"]) for n in names]
    o_ref = torch.from_numpy(np.concatenate([o_all[s] for s in sl]))
    d_ref = torch.from_numpy(np.concatenate([d_all[s] for s in sl]))
    nf_ref = torch.cat([torch.tensor(by[n]["near_far"]).expand(s.stop - s.start, 2) for n, s in zip(names, sl)])
    mask = torch.from_numpy(np.concatenate([m_all[s] for s in sl])).float() / 255
    rgb = torch.from_numpy(np.concatenate([c_all[s] for s in sl])).float() / 255
    gain, bg = 1.7, 0.25
    rgb_ref = (rgb * gain).clamp(max=1) * mask[:, None] + bg * (1 - mask[:, None])
    views = load_views(rays, cams, names, "cpu", True, background=bg, gain=gain)
    assert len(views) == len(o_ref) and views.sizes == [(by[n]["height"], by[n]["width"]) for n in names]
    idx = torch.randint(0, len(o_ref), (5000,), generator=torch.Generator().manual_seed(0))
    idx = torch.cat([idx, torch.tensor([0, sl[0].stop - sl[0].start - 1, sl[0].stop - sl[0].start, len(o_ref) - 1])])
    torch.testing.assert_close(views.origins[idx], o_ref[idx], atol=1e-6, rtol=0)
    torch.testing.assert_close(views.directions[idx], d_ref[idx], atol=1e-6, rtol=0)
    assert torch.equal(views.near_far[idx, 1], nf_ref[idx, 1].float())
    torch.testing.assert_close(views.rgb[idx], rgb_ref[idx], atol=1e-6, rtol=0)
    torch.testing.assert_close(views.mask[idx], mask[idx], atol=0, rtol=0)
    whole = slice(sl[0].stop - sl[0].start, sl[0].stop - sl[0].start + 700)  # a slice across a row end
    torch.testing.assert_close(views.directions[whole], d_ref[whole], atol=1e-6, rtol=0)
    torch.testing.assert_close(views.rgb.clone(), rgb_ref, atol=1e-6, rtol=0)
    pick = mask > 0.5  # a boolean mask selects as it does on a tensor
    torch.testing.assert_close(views.origins[pick], o_ref[pick], atol=1e-6, rtol=0)
    # without masks every pixel is object: the photo itself, at the gain
    plain = load_views(rays, cams, names, "cpu", False, gain=gain)
    torch.testing.assert_close(plain.rgb[idx], (rgb[idx] * gain).clamp(max=1), atol=1e-6, rtol=0)
    assert torch.equal(plain.mask[idx], torch.ones(len(idx)))


def _trainer(views, cfg, log=None, checkpoint=None):
    from stages.nerf.trainer import Trainer

    train, held, cams, aabb = views
    return Trainer(cfg, train, held, cams, aabb, True, torch.device("cpu"), log or (lambda s: None),
                   checkpoint=checkpoint)


def _params(trainer):
    return {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}


def test_fixed_seed_gives_the_same_field_on_cpu(views):
    runs = []
    for _ in range(2):
        t = _trainer(views, _small_cfg(max_steps=25))
        t.fit()
        runs.append(_params(t))
    assert runs[0].keys() == runs[1].keys()
    for k in runs[0]:
        assert torch.equal(runs[0][k], runs[1][k]), k
    other = _trainer(views, _small_cfg(max_steps=25, seed=1))
    other.fit()
    assert not torch.equal(_params(other)["density"], runs[0]["density"])


def test_a_slow_machine_gives_the_same_field(views, monkeypatch):
    """The schedule runs on steps: a clock that runs 200x faster than the work (a loaded machine, as
    seen by the trainer) changes nothing in the field, coarse-to-fine and learning-rate decay included."""
    import stages.nerf.trainer as train_mod

    cfg = _small_cfg(max_steps=30, coarse_to_fine_levels=2, upsample_at=[0.5], time_budget_s=1e6)
    quiet = _trainer(views, cfg)
    quiet.fit()
    real = time.perf_counter
    start = real()
    monkeypatch.setattr(train_mod.time, "perf_counter", lambda: start + 200 * (real() - start))
    busy = _trainer(views, cfg)
    busy.fit()
    assert busy.seconds > 50 * quiet.seconds and busy.stopped_by == quiet.stopped_by == "step cap"
    for k, v in _params(quiet).items():
        assert torch.equal(v, _params(busy)[k]), k


def test_the_time_budget_only_caps_and_says_so(views):
    logs = []
    t = _trainer(views, _small_cfg(max_steps=10**6, time_budget_s=0.5), log=logs.append)
    t.fit()
    assert t.stopped_by == "time budget" and t.step < 10**6
    assert any("WARNING" in line and "depends on how fast the machine" in line for line in logs), logs
    # the schedule was the steps', not stretched to the budget: the learning rate barely decayed
    assert t.progress() < 0.01


def test_the_convergence_stop_ends_a_plateaued_run_and_reports_it(views):
    """Learning rates of zero: the held-out PSNR cannot improve, so after the patience (3 checks of 5
    steps past the first) the run ends at step 20 of 400, stopped_by 'converged'."""
    cfg = _small_cfg(max_steps=400, eval_every=5, early_stop_patience=3, early_stop_after=0.0,
                     lr_density=0.0, lr_colour=0.0)
    t = _trainer(views, cfg)
    t.fit()
    assert t.stopped_by == "converged" and t.step == 20, (t.stopped_by, t.step)
    assert "held-out PSNR stopped improving" in t.stop_reason


def _held_weights_spread(t, n=2048):
    """Mean distortion (weight spread along the ray) and mean density TV of a trained field."""
    from stages.nerf.grid import total_variation
    from stages.nerf.field import render_grid

    h = t.held
    idx = torch.arange(0, len(h), max(1, len(h) // n))[:n]
    with torch.no_grad():
        out = render_grid(t.model, h.origins[idx], h.directions[idx], h.near_far[idx, 0], h.near_far[idx, 1],
                          t.background(), want_distortion=True)
        ids = torch.arange(0, t.model.density.shape[0], 7)
        tv = total_variation(t.model.density, t.model.res, ids)
    return float(out["distortion"].mean()), float(tv)


@pytest.mark.parametrize("key", ["tv_density", "distortion_weight"])
def test_each_regulariser_does_what_it_is_for(views, key):
    """nerf.tv_density makes the density grid smoother (lower total variation); nerf.distortion_weight
    pulls each ray's weight together (lower distortion loss). Same seed and steps, with and without.
    Measured (60 steps, 48³): TV 0.061 -> 0.0053 at 0.05, a strong weight for the row-wise pull
    (held-out 20.0 -> 19.8 dB); distortion 0.028 -> 0.016 at 1.0 (held-out 20.0 -> 18.8 dB: tighter, not
    better, this early)."""
    base = _small_cfg(max_steps=60)
    plain = _trainer(views, base)
    plain.fit()
    reg = _trainer(views, dataclasses.replace(base, **{key: 0.05 if key == "tv_density" else 1.0}))
    reg.fit()
    (d0, tv0), (d1, tv1) = _held_weights_spread(plain), _held_weights_spread(reg)
    if key == "tv_density":
        assert tv1 < 0.7 * tv0, (tv0, tv1, d0, d1)
    else:
        assert d1 < 0.8 * d0, (d0, d1, tv0, tv1)


def test_total_variation_stops_where_tv_until_says(views):
    """tv_until=0 is no smoothing at all (the same field, bit for bit); tv_until=0.5 smooths the first
    half of the schedule and leaves the grid smoother than none, less smooth than smoothing throughout."""
    base = _small_cfg(max_steps=40)
    fields = {}
    for name, kw in {"none": {}, "zero": {"tv_density": 0.05, "tv_until": 0.0},
                     "half": {"tv_density": 0.05, "tv_until": 0.5}, "all": {"tv_density": 0.05}}.items():
        t = _trainer(views, dataclasses.replace(base, **kw))
        t.fit()
        fields[name] = (_params(t), _held_weights_spread(t)[1])
    assert all(torch.equal(fields["none"][0][k], fields["zero"][0][k]) for k in fields["none"][0])
    tv = {k: v[1] for k, v in fields.items()}
    assert tv["all"] < tv["half"] < tv["none"], tv


def test_interrupted_training_resumes_to_the_uninterrupted_result(views, tmp_path):
    cfg = _small_cfg(max_steps=30)
    ref = _trainer(views, cfg)
    ref.fit()

    ckpt = tmp_path / "checkpoint.pt"
    t = _trainer(views, cfg, checkpoint=ckpt)
    step_fn = t.train_step

    def interrupt_at_17():
        if t.step == 17:
            raise KeyboardInterrupt
        return step_fn()

    t.train_step = interrupt_at_17
    with pytest.raises(KeyboardInterrupt):
        t.fit()
    assert ckpt.is_file() and t.step == 17
    # the checkpoint is a plain tensor file: it loads without unpickling code
    assert torch.load(ckpt, weights_only=True)["step"] == 17

    logs = []
    resumed = _trainer(views, cfg, log=logs.append, checkpoint=ckpt)
    resumed.fit()
    assert any("resumed from checkpoint at step 17" in s for s in logs)
    assert resumed.step == ref.step == 30
    a, b = _params(ref), _params(resumed)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k


def test_non_finite_rays_skip_the_step_and_lower_the_learning_rate(views):
    train, held, cams, aabb = views
    poisoned = dataclasses.replace(train, rgb=train.rgb.clone())
    poisoned.rgb[::50] = float("nan")  # every batch of 1024 holds some
    logs = []
    t = _trainer((poisoned, held, cams, aabb), _small_cfg(max_steps=5, max_nonfinite_steps=2), log=logs.append)
    from stages.nerf.data import TrainingError

    with pytest.raises(TrainingError, match="non-finite steps; lower nerf.lr_density"):
        t.fit()
    assert t.events["nonfinite_steps"] == 3
    assert any("non-finite loss or gradient; step skipped, learning rate lowered to 0.5" in s for s in logs)
    assert all(torch.isfinite(v).all() for v in _params(t).values())


def test_a_too_high_learning_rate_recovers_or_stops_with_a_message(views):
    from stages.nerf.data import TrainingError

    t = _trainer(views, _small_cfg(max_steps=30, lr_density=1e4, lr_colour=1e4))
    try:
        t.fit()
    except TrainingError as e:
        assert "lower nerf.lr_density" in str(e)
    assert all(torch.isfinite(v).all() for v in _params(t).values())


def test_holdout_file_names_the_views(turntable, turntable_posed_run, tmp_path):
    from stages.rays.split import SplitError, holdout_split

    names = [f"v{i:02d}.png" for i in range(10)]
    assert holdout_split(names, 8) == (names[1:8] + names[9:], [names[0], names[8]])
    assert holdout_split(names, 0)[1] == []
    assert holdout_split(names, 3, ["v04.png", "v02.png"])[1] == ["v02.png", "v04.png"]
    with pytest.raises(SplitError, match="not among the registered views: nope.png"):
        holdout_split(names, 8, ["nope.png"])
    with pytest.raises(SplitError, match="only 1 training views"):
        holdout_split(names[:3], 8, names[:2])
    # and through the stage: a bad --holdout file is a clear stage error before any training
    ws = tmp_path / "ws"
    shutil.copytree(turntable_posed_run[0], ws)
    bad = tmp_path / "holdout.txt"
    bad.write_text("# views to hold out\nnot_a_view.png\n")
    with pytest.raises(StageError, match="not_a_view.png"):
        reconstruct(_inputs(turntable, holdout=bad), ws, load_config("tiny"), until="nerf", log=lambda s: None)
    with pytest.raises(StageError, match="does not exist"):
        reconstruct(_inputs(turntable, holdout=tmp_path / "missing.txt"), ws, load_config("tiny"), until="nerf",
                    log=lambda s: None)


def test_vanilla_model_trains_on_the_same_data_path(views):

    cfg = _small_cfg(model="vanilla", max_steps=6, eval_every=3, eval_rays=256, vanilla_batch_rays=128,
                     vanilla_coarse_samples=16, vanilla_fine_samples=16, vanilla_width=64)
    t = _trainer(views, cfg)
    t.fit()
    assert t.step == 6 and len(t.curve) == 2
    assert all(np.isfinite(c["holdout_psnr_db"]) for c in t.curve)
    assert all(torch.isfinite(v).all() for v in _params(t).values())
    assert any("vanilla NeRF" in d for d in t.decisions)


def test_padding_rays_are_never_trained_on_nor_scored():
    """Rays of padding pixels (no real photo behind them) are never drawn for a training batch, and
    the held-out PSNR leaves them out: a view rendered exactly on its real pixels scores inf whatever
    its padding holds."""
    from stages.nerf.field import GridField
    from stages.nerf.data import Views
    from stages.nerf.evaluate import evaluate_views
    from stages.nerf.model import render_views

    torch.manual_seed(0)
    H, W = 16, 20  # SSIM's window is 11 px
    ys, xs = torch.meshgrid(torch.linspace(-0.3, 0.3, H), torch.linspace(-0.4, 0.4, W), indexing="ij")
    d = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)
    d = d / d.norm(dim=1, keepdim=True)
    o = torch.tensor([0.0, 0.0, -3.0]).expand_as(d).contiguous()
    field = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), (9, 9, 9))
    with torch.no_grad():
        field.density.normal_(0.0, 4.0)
        field.colour.uniform_(-2.0, 2.0)
    valid = torch.ones(H * W, dtype=torch.bool)
    valid[:W] = False  # the top row is padding
    bg = torch.ones(3)
    views = Views(["v"], o, d, torch.zeros(H * W, 3), torch.ones(H * W), torch.tensor([[1.0, 5.0]]).expand(H * W, 2),
                  [(H, W)], valid)
    pred = render_views(field, views, bg)[0]["rgb"].reshape(-1, 3).clamp(0, 1)
    views.rgb = torch.where(valid[:, None], pred, 1.0 - pred)  # the padding holds something else
    row = evaluate_views(field, views, bg)[0]
    assert row["psnr_db"] == float("inf") and row["valid_fraction"] == pytest.approx(1 - 1 / H)
    everything = dataclasses.replace(views, valid=None)
    assert evaluate_views(field, everything, bg)[0]["psnr_db"] < 30
    idx = views.sample(20000, torch.Generator().manual_seed(1))
    assert bool(valid[idx].all()) and len(torch.unique(idx)) == int(valid.sum())


def test_exposure_gain_is_taken_from_the_object_pixels_and_bounded():
    """The gain takes the 99th percentile of the object's brightest channel to the target: a dark
    object beside a white background gets the object's gain, not 1; a normal photo gets 1 (never
    darkened); a black one the cap."""
    from stages.nerf.data import exposure_gain

    rng = np.random.default_rng(0)
    obj = rng.integers(0, 31, (10000, 3)).astype(np.uint8)  # a dark object: channels 0-30
    white = np.full((10000, 3), 255, np.uint8)
    rgb = np.concatenate([obj, white])
    inside = np.r_[np.ones(10000), np.zeros(10000)]
    level = np.percentile(obj.max(1), 99) / 255.0
    assert exposure_gain(rgb, inside, 0.9, 8.0) == pytest.approx(0.9 / level)
    assert exposure_gain(rgb, np.ones(20000), 0.9, 8.0) == 1.0  # the white background counted: no gain
    assert exposure_gain(white, np.ones(10000), 0.9, 8.0) == 1.0
    assert exposure_gain(np.zeros((100, 3), np.uint8), np.ones(100), 0.9, 8.0) == 8.0
    assert exposure_gain(obj, np.zeros(10000), 0.9, 8.0) == 1.0  # nothing to judge by


def test_a_render_at_the_gain_goes_back_to_the_photos_exposure_by_the_over_operator():
    """A field colour c at opacity a over white, trained at gain g, renders a g c + (1 - a); back at the
    photos' exposure that is a c + (1 - a) with masks (the white was never brightened), and the whole
    picture over g without them."""
    from stages.nerf.evaluate import to_photo_exposure

    c = torch.tensor([[0.1, 0.05, 0.02], [0.08, 0.0, 0.12]])
    a = torch.tensor([1.0, 0.3])
    g, white = 4.0, torch.ones(3)
    rendered = a[:, None] * (g * c) + (1 - a[:, None]) * white
    assert torch.allclose(to_photo_exposure(rendered, a, white, g, True), a[:, None] * c + (1 - a[:, None]), atol=1e-6)
    assert torch.allclose(to_photo_exposure(rendered, a, white, g, False), rendered / g)
    assert torch.equal(to_photo_exposure(rendered, a, white, 1.0, True), rendered)


@pytest.mark.slow  # 20-45 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_a_dark_capture_trains_at_the_gain_and_gives_back_photo_colours(tmp_path, turntable):
    """Photos darkened x 0.2: the nerf stage trains at ~5x (its targets the object brightened, over the
    same white background), and the depth stage's colours come back at the photos' exposure."""
    import cv2

    dark = tmp_path / "dark"
    shutil.copytree(turntable, dark)
    for p in (dark / "images").glob("*.jpg"):
        img = cv2.imread(str(p)).astype(np.float32)
        cv2.imwrite(str(p), np.clip(img * 0.2, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 98])
    cfg = load_config("tiny", overrides=["nerf.max_steps=60", "nerf.eval_max_views=1"])
    rep = reconstruct(RunInputs(image_dir=dark / "images", mask_dir=dark / "masks", poses=dark / "transforms.json"),
                      tmp_path / "ws", cfg, until="depth", log=lambda s: None)
    gain = rep["nerf"]["exposure_gain"]
    assert 3.5 < gain < 6.5, gain
    spec = json.loads((tmp_path / "ws" / "nerf" / "model.json").read_text())
    assert spec["exposure_gain"] == pytest.approx(gain, rel=1e-3)
    # the depth stage's colours are the field's divided by the gain: as dark as the photos
    ws = tmp_path / "ws"
    name = json.loads((ws / "nerf" / "split.json").read_text())["train"][0]
    z = np.load(ws / "depth" / f"{name}.npz")
    photo = cv2.imread(str(ws / "rays" / "images" / f"{name}.png"))[..., ::-1]
    mask = cv2.imread(str(ws / "rays" / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 127
    sel = mask & (z["z_depth_rendered"] > 0)
    ratio = z["rgb"][sel].mean() / photo[sel].mean()
    assert 0.6 < ratio < 1.4, ratio


def test_subpixel_offsets_are_one_per_cell_of_the_pixel():
    from stages.nerf.data import TrainingError
    from stages.nerf.model import subpixel_offsets

    fixed = subpixel_offsets(3, 4)
    assert fixed.shape == (3, 4, 2)
    assert sorted(map(tuple, fixed[0].tolist())) == [(-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25)]
    assert torch.equal(subpixel_offsets(1, 1), torch.zeros(1, 1, 2, dtype=torch.float64))
    s = 3
    drawn = subpixel_offsets(500, s * s, torch.Generator().manual_seed(0))
    # each ray lies in its own 1/s x 1/s cell of the pixel, and covers that cell uniformly
    cell = torch.floor((drawn + 0.5) * s)
    assert torch.equal(cell, torch.floor((subpixel_offsets(500, s * s) + 0.5) * s))
    assert drawn.abs().max() < 0.5
    within = (drawn + 0.5) * s - cell
    assert within.mean().item() == pytest.approx(0.5, abs=0.02) and within.std().item() == pytest.approx(12 ** -0.5, abs=0.02)
    with pytest.raises(TrainingError, match="square"):
        subpixel_offsets(1, 2)


def test_rays_off_the_pixel_centre_go_through_the_offset_point(views):
    from vision.geometry import pixels_to_rays
    from stages.nerf.model import pixel_rays

    train, _, cams, _ = views
    H, W = train.sizes[1]
    idx = torch.tensor([H * W + 5, H * W + 7 * W + 3, 2 * H * W - 1])  # view 1 (and its last pixel)
    offsets = torch.tensor([[[0.3, -0.2], [-0.45, 0.45]]], dtype=torch.float64).expand(3, -1, -1)
    o, d, near, far = pixel_rays(train, idx, offsets)
    assert o.shape == (6, 3) and d.shape == (6, 3) and near.shape == (6,)
    cam = cams[1]
    pix = (idx - H * W).numpy()
    uv = np.stack([pix % W + 0.5, pix // W + 0.5], 1).repeat(2, 0) + offsets.reshape(-1, 2).numpy()
    o_ref, d_ref = pixels_to_rays(uv, np.asarray(cam["K"]), np.asarray(cam["c2w"]))
    np.testing.assert_allclose(d.numpy(), d_ref, atol=1e-6)
    np.testing.assert_allclose(o.numpy(), o_ref, atol=1e-6)
    np.testing.assert_allclose(torch.stack([near, far], 1).numpy(), np.tile(cam["near_far"], (6, 1)), atol=1e-6)
    centre = pixel_rays(train, idx, None)
    assert torch.equal(centre[1], train.directions[idx])
    # offsets of zero are the centre rays
    assert torch.allclose(pixel_rays(train, idx, torch.zeros(3, 2, 2, dtype=torch.float64))[1].reshape(3, 2, 3)[:, 0],
                          centre[1], atol=1e-7)


def test_a_pixel_of_many_rays_sees_a_silhouette_as_the_fraction_it_covers():
    """An opaque half-space seen square-on: a pixel rendered as the mean of s x s rays is covered by
    the fraction of its area the half-space fills, to within the 1/(2s) of one column of cells; one
    ray through its centre says 0 or 1."""
    from stages.nerf.field import GridField
    from stages.nerf.data import CameraRays, PixelColours, Views
    from stages.nerf.model import render_views

    H = W = 12
    f = 40.0
    cam = {"width": W, "height": H, "K": [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], "near_far": [1.0, 5.0],
           "c2w": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -3.0], [0, 0, 0, 1]]}
    rays = CameraRays([cam], "origins", "cpu")
    blank = torch.zeros(H * W, 3, dtype=torch.uint8)
    views = Views(["v"], rays, rays.column("directions"),
                  PixelColours(blank, torch.full((H * W,), 255, dtype=torch.uint8), True, 1.0, 1.0, "rgb"),
                  PixelColours(blank, torch.full((H * W,), 255, dtype=torch.uint8), True, 1.0, 1.0, "mask"),
                  rays.column("near_far"), [(H, W)])
    # a plate at z = 0 (3 units from the camera), opaque for x > edge_x: its edge falls at u = 6.42,
    # off any pixel's centre and any cell boundary
    u_edge = 6.42
    edge_x = (u_edge - W / 2) * 3.0 / f
    res = (641, 9, 9)
    field = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), res)
    with torch.no_grad():
        x = torch.linspace(-1, 1, res[0])[:, None, None]
        z = torch.linspace(-1, 1, res[2])[None, None, :]
        raw = torch.where((x > edge_x) & (z.abs() < 1e-6), 60.0, -60.0).expand(*res)
        field.density.copy_(raw.reshape(field.density.shape))
    cols = torch.arange(W, dtype=torch.float64)
    covered = (cols + 1 - u_edge).clamp(0, 1)
    for s, tol in ((1, 0.5), (4, 1 / 8 + 0.03)):
        opacity = render_views(field, views, torch.ones(3), per_pixel=s * s)[0]["opacity"].double()
        err = (opacity[H // 2] - covered).abs()
        assert err.max() <= tol, (s, opacity[H // 2], covered)
        if s == 1:
            assert err.max() > 0.3  # the centre ray misses the partial cover


def test_training_on_many_rays_a_pixel_fits_the_photos(views):
    curves = {}
    for s in (1, 4):
        t = _trainer(views, _small_cfg(pixel_samples=s, batch_rays=1024 * s, max_steps=60, eval_every=20))
        t.fit()
        assert t.step == 60 and t.events["nonfinite_steps"] == 0
        curves[s] = [c["holdout_psnr_db"] for c in t.curve]
    # measured: 19.3 -> 20.0 dB on one ray a pixel, 19.4 -> 20.2 dB on four, the same pixels a step
    for s, curve in curves.items():
        assert all(np.isfinite(curve)) and curve[-1] > curve[0] + 0.5, curves
    assert curves[4][-1] > curves[1][-1] - 0.3, curves


def test_many_rays_a_pixel_need_the_cameras():
    from stages.nerf.data import TrainingError, Views
    from stages.nerf.model import pixel_rays, subpixel_offsets

    n = 4
    views = Views(["v"], torch.zeros(n, 3), torch.tensor([[0.0, 0, 1]]).expand(n, 3), torch.zeros(n, 3),
                  torch.ones(n), torch.tensor([[1.0, 2.0]]).expand(n, 2), [(2, 2)])
    with pytest.raises(TrainingError, match="cameras"):
        pixel_rays(views, torch.arange(n), subpixel_offsets(n, 4))
    assert pixel_rays(views, torch.arange(n), None)[1].shape == (n, 3)


def test_views_at_a_coarser_mip_are_block_means_seen_through_the_blocks_centres(turntable_posed_run):
    """load_views(downscale=f): a coarse pixel's ray is the full view's ray through its block's centre
    (checked against pixels_to_rays), and its target is the mean of the block's targets (composited on
    the background, so a rim block mixes object and background by the mask's share) to the 8-bit step."""
    from vision.geometry import pixels_to_rays
    from stages.nerf.data import load_views

    ws, _ = turntable_posed_run
    rays = ws / "rays"
    cams = json.loads((rays / "cameras.json").read_text())
    names = [cams[2]["name"], cams[0]["name"]]
    by = {c["name"]: c for c in cams}
    bg = 0.25
    full = load_views(rays, cams, names, "cpu", True, background=bg)
    for f in (2, 3):
        coarse = load_views(rays, cams, names, "cpu", True, background=bg, downscale=f)
        start_full = start = 0
        for n in names:
            H, W = by[n]["height"], by[n]["width"]
            h, w = H // f, W // f
            assert coarse.sizes[names.index(n)] == (h, w)
            target = coarse.rgb[start:start + h * w].reshape(h, w, 3)
            fine = full.rgb[start_full:start_full + H * W].reshape(H, W, 3)[:h * f, :w * f]
            mean = fine.reshape(h, f, w, f, 3).mean((1, 3))
            assert (target - mean).abs().max() <= 1.5 / 255, (f, n)
            mask = coarse.mask[start:start + h * w].reshape(h, w)
            fine_mask = full.mask[start_full:start_full + H * W].reshape(H, W)[:h * f, :w * f]
            assert (mask - fine_mask.reshape(h, f, w, f).mean((1, 3))).abs().max() <= 0.5 / 255 + 1e-6
            rim = (mask > 0.2) & (mask < 0.8)
            assert rim.sum() > 10  # blocks across the silhouette exist and were checked above
            pick = torch.tensor([0, w - 1, (h // 2) * w + w // 3, h * w - 1])
            uv = np.stack([(pick % w).numpy() * f + f / 2, (pick // w).numpy() * f + f / 2], 1)
            o_ref, d_ref = pixels_to_rays(uv, np.asarray(by[n]["K"]), np.asarray(by[n]["c2w"]))
            np.testing.assert_allclose(coarse.directions[pick + start].numpy(), d_ref, atol=1e-6)
            np.testing.assert_allclose(coarse.origins[pick + start].numpy(), o_ref, atol=1e-6)
            start, start_full = start + h * w, start_full + H * W
        assert len(coarse) == start


def test_the_field_trains_at_the_mip_its_voxel_resolves(views, turntable_posed_run, tmp_path):
    """choose_train_downscale: a grid as fine as the pixels trains on every pixel; one whose voxel spans
    5 pixels, asked for at least 2 a voxel, trains on 2x2 blocks (2.5 pixels a voxel; 4x4 would leave
    1.25), and nerf.train_downscale overrides. Training at the mip fits the held-out views."""
    from stages.nerf.capacity import choose_train_downscale
    from stages.nerf.data import load_views

    train, held, cams, aabb = views
    fine, info = choose_train_downscale(_small_cfg(max_resolution=512, voxels_per_pixel=1.0), cams, aabb)
    assert fine == 1 and info["pixels_per_voxel"] == pytest.approx(1.0, rel=0.15)
    coarse_cfg = _small_cfg(max_resolution=512, voxels_per_pixel=0.2, train_pixels_per_voxel=2.0)
    f, info = choose_train_downscale(coarse_cfg, cams, aabb)
    assert info["pixels_per_voxel"] == pytest.approx(5.0, rel=0.15) and f == 2
    assert choose_train_downscale(dataclasses.replace(coarse_cfg, train_pixels_per_voxel=0), cams, aabb)[0] == 1
    assert choose_train_downscale(dataclasses.replace(coarse_cfg, train_downscale=3), cams, aabb)[0] == 3
    ws, _ = turntable_posed_run
    all_cams = json.loads((ws / "rays" / "cameras.json").read_text())
    mip = load_views(ws / "rays", all_cams, train.names, "cpu", True, downscale=2)
    t = _trainer((mip, held, cams, aabb), _small_cfg(max_steps=60, eval_every=20))
    t.fit()
    curve = [c["holdout_psnr_db"] for c in t.curve]
    assert t.events["nonfinite_steps"] == 0 and curve[-1] > curve[0] + 0.5, curve


def test_the_depth_prior_follows_its_pixels_to_their_blocks(tmp_path):
    """training_depth_prior(downscale=f): a prior pixel (x, y) of a training view lands on block
    (x // f, y // f) of that view in the coarse training Views, the cropped edge drops out, and the
    held-out view's pixels never reach training."""
    from stages.nerf.data import training_depth_prior

    cams = [{"name": "a", "width": 5, "height": 4, "offset": 0}, {"name": "held", "width": 5, "height": 4, "offset": 20},
            {"name": "b", "width": 6, "height": 3, "offset": 40}]
    # (view, x, y, t): a's pixel at x 4 lies in the column a 2x2 crop of 5 columns drops, b's at y 2 in
    # the row a crop of 3 rows drops
    prior = [("a", 0, 0, 1.0), ("a", 3, 3, 2.0), ("a", 4, 1, 3.0), ("held", 1, 1, 9.0), ("b", 3, 1, 4.0),
             ("b", 5, 0, 5.0), ("b", 1, 2, 6.0)]
    by = {c["name"]: c for c in cams}
    g = [by[v]["offset"] + y * by[v]["width"] + x for v, x, y, _ in prior]
    np.savez(tmp_path / "prior.npz", ray_index=np.array(g), t=np.array([p[3] for p in prior]))
    idx, t, _ = training_depth_prior(tmp_path / "prior.npz", [by["a"], by["b"]], downscale=2)
    # coarse a: 2x2 blocks (20 -> 4 rays); coarse b: 3x1 (starts at 4)
    got = dict(zip(t.tolist(), idx.tolist()))
    assert got == {1.0: 0, 2.0: 1 * 2 + 1, 4.0: 4 + 0 * 3 + 1, 5.0: 4 + 0 * 3 + 2}, got
    full_idx, full_t, _ = training_depth_prior(tmp_path / "prior.npz", [by["a"], by["b"]])
    assert dict(zip(full_t.tolist(), full_idx.tolist())) == {1.0: 0, 2.0: 18, 3.0: 9, 4.0: 20 + 9, 5.0: 20 + 5,
                                                             6.0: 20 + 13}


def test_the_depth_prior_can_keep_one_source(tmp_path):
    """nerf.depth_prior_sources: 'sfm' keeps the SfM points' rays only, 'photo-consistent' the others."""
    from stages.nerf.data import training_depth_prior

    cam = {"name": "a", "width": 4, "height": 2, "offset": 0}
    np.savez(tmp_path / "prior.npz", ray_index=np.array([0, 3, 5, 6]), t=np.array([1.0, 2.0, 3.0, 4.0], np.float32),
             source=np.array([0, 1, 1, 0], np.int8))
    for sources, want in (("all", [1.0, 2.0, 3.0, 4.0]), ("sfm", [2.0, 3.0]), ("photo-consistent", [1.0, 4.0])):
        idx, t, _ = training_depth_prior(tmp_path / "prior.npz", [cam], sources=sources)
        assert t.tolist() == want and idx.tolist() == [{1.0: 0, 2.0: 3, 3.0: 5, 4.0: 6}[x] for x in want], sources


def test_the_mvs_prior_carries_each_depth_to_its_training_pixel(tmp_path):
    """mvs_depth_prior: an mvs depth pixel of a plane z = 2 at half the photo's size lands on the training
    pixel that holds its centre, at the distance of its point along that pixel's ray (half a training pixel
    off its centre at most), weighted by its confidence; a view not among the training views, and pixels
    without a depth, give none."""
    import json

    from stages.nerf.data import mvs_depth_prior

    W, H, f = 8, 6, 10.0
    K_full = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    K_half = np.diag([0.5, 0.5, 1.0]) @ K_full
    z = np.full((H // 2, W // 2), 2.0, np.float32)
    z[0, 0] = 0.0  # no depth there
    conf = np.linspace(0.5, 1.0, z.size, dtype=np.float32).reshape(z.shape)
    rows = []
    for name in ("a", "held"):
        np.savez(tmp_path / f"{name}.npz", z_depth=z, confidence=conf)
        rows.append({"name": name, "width": W // 2, "height": H // 2, "K": K_half.tolist()})
    (tmp_path / "views.json").write_text(json.dumps({"working_scale": 0.5, "views": rows}))
    cam = {"name": "a", "width": W, "height": H, "offset": 0, "K": K_full.tolist()}
    idx, t, w = mvs_depth_prior(tmp_path, [cam])
    assert len(idx) == z.size - 1  # the held-out view's depths never reach training
    v, u = np.nonzero(z > 0)
    assert idx.tolist() == ((2 * v + 1) * W + 2 * u + 1).tolist()
    # the training pixel's ray through its centre meets the plane z = 2 at this distance
    cu, cv = (idx.numpy() % W) + 0.5, (idx.numpy() // W) + 0.5
    t_pixel = 2.0 * np.sqrt(1 + ((cu - W / 2) / f) ** 2 + ((cv - H / 2) / f) ** 2)
    assert np.all(np.abs(t.numpy() - t_pixel) < 2.0 * 0.5 / f * 1.01 * np.sqrt(2))
    assert np.allclose(w.numpy(), conf[v, u])
    # at train_downscale 2 the field's pixel is the mvs pixel: the distance is that pixel's exactly
    idx2, t2, _ = mvs_depth_prior(tmp_path, [cam], downscale=2)
    assert idx2.tolist() == (v * (W // 2) + u).tolist()
    t_exact = 2.0 * np.sqrt(1 + ((u + 0.5 - W / 4) / (f / 2)) ** 2 + ((v + 0.5 - H / 4) / (f / 2)) ** 2)
    assert np.allclose(t2.numpy(), t_exact, rtol=1e-6)
