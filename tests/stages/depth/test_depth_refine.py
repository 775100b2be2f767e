"""The depth stage's photometric refinement of one view: judged depths move to where the photos agree,
unjudged ones stay, disagreeing ones go (on the closed-form plane renders of tests/vision)."""
import dataclasses

import numpy as np
import pytest
import torch

from vision import photoconsistency

from stages.depth.config import DepthConfig
from stages.depth.refine import refine_view
from tests.vision.test_photoconsistency import F, K, REF, SOURCES, H, W, render_plane


def _cams():
    return [{"K": K.tolist(), "c2w": c.tolist()} for c in [REF, *SOURCES]]


@pytest.mark.parametrize("search", ["ray", "surface"])
def test_the_depth_stage_refines_judged_depths_keeps_unjudged_and_drops_disagreeing(search):
    cfg = dataclasses.replace(DepthConfig(), refine_search=search)
    imgs = [render_plane(c)[0] for c in [REF, *SOURCES]]
    z_true = render_plane(REF)[1]
    ok = np.zeros((H, W), bool)
    ok[6:H - 6, 6:W - 6] = True
    footprint = float(np.median(z_true)) / F
    z_init = np.where(ok, z_true + 3 * footprint, 0.0)
    z, score, row = refine_view(cfg, z_init, ok, 0, imgs, _cams(), np.zeros(3))
    err = np.abs(z - z_true)[ok] / footprint
    assert np.median(err) < 0.15 and row["refined_fraction"] > 0.9
    assert row["sources"] == 3
    assert np.all(z[~ok] == 0) and np.all(score[~ok] == photoconsistency.NO_SCORE)

    # a textureless view: nothing can be judged, the rendered depth stays
    flat = [torch.full((H, W), 0.5)] * 4
    z, score, row = refine_view(cfg, z_init, ok, 0, flat, _cams(), np.zeros(3))
    assert np.array_equal(z, z_init) and row["refined_fraction"] == 0 and row["rejected_fraction"] == 0

    # photos that agree on no depth at all (unrelated noise): those depths are dropped, not fused
    rng = np.random.default_rng(1)
    noise = [torch.from_numpy(rng.uniform(0, 1, (H, W)).astype(np.float32)) for _ in range(4)]
    z, score, row = refine_view(cfg, z_init, ok, 0, noise, _cams(), np.zeros(3))
    assert row["rejected_fraction"] > 0.8
    assert np.all(z[ok & (score < cfg.refine_min_score) & (score > photoconsistency.NO_SCORE)] == 0)
