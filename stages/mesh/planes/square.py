"""Planes squared in a levelled frame (z up from the ground): level, upright, and onto the sides.

Pure functions on the plane dicts of ``planes.find_planes`` ({normal, offset, centre, area, ...}).
"""
from __future__ import annotations

import numpy as np


def sides_azimuth(planes: list[dict], max_deg: float):
    """The direction of the sides: the area-weighted median azimuth, modulo 90 deg, of the upright
    planes (normal z exactly 0) within ``max_deg`` of their area-weighted mean direction; None with
    fewer than two upright planes."""
    upright = [p for p in planes if p["normal"][2] == 0.0]
    if len(upright) < 2:
        return None
    azimuth = np.array([np.arctan2(p["normal"][1], p["normal"][0]) for p in upright])
    area = np.array([p["area"] for p in upright], np.float64)
    # four times the azimuth: directions 90 deg apart agree, so a box's sides vote together
    dominant = float(np.angle(np.sum(area * np.exp(4j * azimuth))) / 4)
    off = off_sides(azimuth, dominant)
    near = np.abs(off) <= np.radians(max_deg)
    if near.sum() >= 2:  # the area-weighted median of those near it: a wall turned off does not pull
        o, w = off[near], area[near]
        order = np.argsort(o)
        dominant += float(o[order][np.searchsorted(np.cumsum(w[order]), 0.5 * w.sum())])
    return dominant


def off_sides(azimuth, dominant: float):
    """How far an azimuth is from parallel or square to ``dominant``, in (-45, 45] deg (radians)."""
    return (np.asarray(azimuth) - dominant + np.pi / 4) % (np.pi / 2) - np.pi / 4


def nearest_square(normal, sides, max_deg: float):
    """The square normal nearest ``normal`` in a levelled frame (z up), or None when it leans more than
    ``max_deg`` from both upright and level: level (0, 0, +-1); upright, and turned onto the ``sides``
    azimuth (sides_azimuth; None: not turned) when within ``max_deg`` of parallel or square to them.
    Returns (normal, onto_sides)."""
    n = np.asarray(normal, np.float64)
    if abs(n[2]) >= np.cos(np.radians(max_deg)):
        return np.array([0.0, 0.0, np.sign(n[2])]), False
    if abs(n[2]) > np.sin(np.radians(max_deg)) or np.hypot(n[0], n[1]) == 0:
        return None
    upright = np.array([n[0], n[1], 0.0]) / np.hypot(n[0], n[1])
    a = float(np.arctan2(n[1], n[0]))
    off = float(off_sides(a, sides)) if sides is not None else np.inf
    if off == 0.0:
        return upright, True  # as it is: cos and sin of its azimuth would move an axis normal by an ulp
    if abs(off) <= np.radians(max_deg):
        return np.array([np.cos(a - off), np.sin(a - off), 0.0]), True
    return upright, False


def square_planes(planes: list[dict], max_deg: float) -> list[float]:
    """In a frame whose z is up from the ground: a plane within ``max_deg`` of upright is made exactly
    upright (its normal's z dropped), within ``max_deg`` of level exactly level, each about the centre
    of the faces it was fitted to; the others are left. Then the upright planes within ``max_deg`` of
    parallel or square to their dominant direction (sides_azimuth) are turned onto it: the fused sides'
    azimuths are off by 0.1 deg, but the photos, judging a small dark wall, turned the sample's hole
    walls 0.7-1.1 deg from the sides they are parallel to; such a plane is marked ``square_to_sides``
    and the photos only move it. Updates the planes in place; returns per plane the angle it turned, in
    degrees (0 for those left)."""
    turned = []
    for p in planes:
        sq = nearest_square(p["normal"], None, max_deg)
        turned.append(0.0 if sq is None else turn_plane(p, sq[0]))
    sides = sides_azimuth(planes, max_deg)
    if sides is not None:
        for i, p in enumerate(planes):
            if p["normal"][2] != 0.0:
                continue
            sq = nearest_square(p["normal"], sides, max_deg)
            if sq[1]:
                if not np.array_equal(sq[0], p["normal"]):  # (exactly on the sides: left as it is)
                    turned[i] += turn_plane(p, sq[0])
                p["square_to_sides"] = True  # the photos may move it, not turn it
    return turned


def turn_plane(p: dict, m: np.ndarray) -> float:
    """The plane turned to normal ``m`` about the centre of its faces (a fresh fit passes through it,
    so it keeps its place there); returns the angle in degrees."""
    n = np.asarray(p["normal"], np.float64)
    c = np.asarray(p["centre"], np.float64)
    p["normal"], p["offset"] = m, float(m @ c + (p["offset"] - n @ c))
    return float(np.degrees(np.arccos(np.clip(m @ n, -1.0, 1.0))))
