"""Camera RAW files of a known image, for the tests and the bench: a Bayer-mosaiced DNG as LibRaw reads it."""
from __future__ import annotations

import numpy as np


def write_dng(path, rgb_u8: np.ndarray, gain: float = 1.0, focal_35mm: int = 35, white: int = 4095):
    """A Bayer-mosaiced (RGGB) DNG of an sRGB image: linear raw values, gain x the exposure."""
    import tifffile

    v = np.asarray(rgb_u8, np.float64) / 255.0
    lin = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4) * gain  # sRGB decoded
    h, w = (s - s % 2 for s in lin.shape[:2])
    lin = lin[:h, :w]
    cfa = np.empty((h, w))
    cfa[0::2, 0::2] = lin[0::2, 0::2, 0]
    cfa[0::2, 1::2] = lin[0::2, 1::2, 1]
    cfa[1::2, 0::2] = lin[1::2, 0::2, 1]
    cfa[1::2, 1::2] = lin[1::2, 1::2, 2]
    # the camera's colour space is linear sRGB: ColorMatrix1 (XYZ -> camera) is XYZ -> linear sRGB (D65)
    xyz_to_srgb = [3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570]
    colour_matrix = [v for x in xyz_to_srgb for v in (round(x * 10000), 10000)]
    tags = [(254, "I", 1, 0, True), (33421, "H", 2, (2, 2), True), (33422, "B", 4, (0, 1, 1, 2), True),
            (50706, "B", 4, (1, 4, 0, 0), True), (50708, "s", 0, "Test Camera", True), (50714, "H", 1, 0, True),
            (50717, "H", 1, white, True), (50721, "2i", 9, colour_matrix, True),
            (50778, "H", 1, 21, True), (50728, "2I", 3, [1, 1, 1, 1, 1, 1], True), (271, "s", 0, "TestMake", True),
            (272, "s", 0, "TestModel", True), (37386, "2I", 1, (24, 1), True), (41989, "H", 1, focal_35mm, True)]
    tifffile.imwrite(path, np.clip(cfa * white, 0, white).astype(np.uint16), photometric=32803, planarconfig=1,
                     extratags=tags, metadata=None)
