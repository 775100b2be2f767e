"""What the user hands in, read off the command line's words: photo folders and their masks, pixel points."""
from __future__ import annotations

from pathlib import Path


def photo_inputs(photos: Path) -> tuple[Path, Path | None]:
    """A folder of photos, or a folder holding ``images/`` (and optionally ``masks/``); for
    ``scan/images`` a sibling ``scan/masks`` is found too."""
    image_dir = photos / "images" if (photos / "images").is_dir() else photos
    cands = [photos / "masks", image_dir / "masks"]
    if image_dir.name.lower() == "images":
        cands.append(image_dir.parent / "masks")
    for cand in cands:
        if cand.is_dir():
            return image_dir, cand
    return image_dir, None


def parse_pixel_point(text: str) -> list:
    """'a.jpg:812.5,433;b.jpg:640,401.2' -> [['a.jpg', 812.5, 433.0], ['b.jpg', 640.0, 401.2]]."""
    obs = []
    for part in text.split(";"):
        try:
            photo, uv = part.rsplit(":", 1)
            u, v = (float(x) for x in uv.split(","))
        except ValueError:
            raise ValueError(f"--known-distance-px point '{text}': write it as PHOTO:U,V;PHOTO:U,V "
                             "(the same point in two or more photos, pixels as an image viewer shows them)") from None
        obs.append([photo.strip(), u, v])
    return obs
