"""Depth maps as arrays: the per-pixel merge of two sources by their photo-consistency."""
from __future__ import annotations

import numpy as np

from vision.depth_maps import merge_by_score


def test_the_merge_takes_the_better_judged_depth_and_fills_the_holes():
    # pixels: both, b better | both, a better | a only | b only | neither | a unjudged, b judged
    z_a = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 1.5])
    ok_a = z_a > 0
    s_a = np.array([0.6, 0.9, 0.7, -1.0, -1.0, -1.0])
    z_b = np.array([2.0, 2.0, 0.0, 3.0, 0.0, 2.5])
    s_b = np.array([0.8, 0.7, 0.9, 0.6, 0.9, 0.55])
    z, ok, took = merge_by_score(z_a, ok_a, s_a, z_b, s_b)
    assert z.tolist() == [2.0, 1.0, 1.0, 3.0, 0.0, 2.5]
    assert ok.tolist() == [True, True, True, True, False, True]
    assert took.tolist() == [True, False, False, True, False, True]
    # a depth of b that is 0 is never taken, whatever its score says
    assert not took[4] and not took[2]


def test_without_scores_b_wins_wherever_it_has_a_depth():
    z_a = np.array([1.0, 1.0, 0.0, 0.0])
    z_b = np.array([2.0, 0.0, 3.0, 0.0])
    z, ok, took = merge_by_score(z_a, z_a > 0, np.full(4, 0.99), z_b)
    assert z.tolist() == [2.0, 1.0, 3.0, 0.0] and ok.tolist() == [True, True, True, False]
    assert took.tolist() == [True, False, True, False]
