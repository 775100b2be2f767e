"""stages.depth.evidence: the field's and the mvs stage's depth maps judged by the training photos on a
held-out view, on a textured plane rendered in closed form: the true depth is confirmed, a depth two
footprints off is not, and a source with holes covers less."""
from types import SimpleNamespace

import numpy as np

from stages.depth.evidence import compare_on_held_out
from tests.vision.test_photoconsistency import F, K, REF, SOURCES, render_plane

CFG = SimpleNamespace(refine_patch_radius=2, refine_sources=3, refine_top_k=2, refine_min_score=0.5)


def test_true_depths_are_confirmed_and_wrong_ones_are_not():
    held_img, z_true = render_plane(REF)
    train = [render_plane(c)[0] for c in SOURCES]
    grays = train + [held_img]
    work = [{"K": K.tolist(), "c2w": c.tolist()} for c in SOURCES + [REF]]
    footprint = float(np.median(z_true)) / F
    wrong = z_true + 6.0 * footprint  # as far off as a false floor
    holes = z_true.copy()
    holes[:, : z_true.shape[1] // 2] = 0.0  # half the view without depth
    ev = compare_on_held_out([3], [0, 1, 2], {3: z_true}, {3: holes}, grays, work, np.zeros(3), [0.01] * 4, CFG)
    assert ev["views"] == 1
    # the border's patches reach outside the sources: most, not all, of the view is confirmed
    assert ev["confirmed_fraction_field"] > 0.6
    assert abs(ev["confirmed_fraction_mvs"] - ev["confirmed_fraction_field"] / 2) < 0.1
    assert ev["agree_fraction"] == 1.0 and ev["median_ncc_shared_field"] > 0.9
    bad = compare_on_held_out([3], [0, 1, 2], {3: wrong}, {3: z_true}, grays, work, np.zeros(3), [0.01] * 4, CFG)
    assert bad["confirmed_fraction_field"] < 0.2 * bad["confirmed_fraction_mvs"]
    assert bad["agree_fraction"] == 0.0 and bad["median_ncc_shared_field"] < bad["median_ncc_shared_mvs"] - 0.3
    # no held-out view with both maps: nothing to say
    assert compare_on_held_out([3], [0, 1, 2], {}, {3: z_true}, grays, work, np.zeros(3), [0.01] * 4, CFG) is None
