"""Which views train the field and which are held out to judge it: decided once, here, so that no
stage after this one (the multi-view stereo before the field included) lets a held-out photo reach
training."""
from __future__ import annotations

import json
from pathlib import Path

from stages.base import StageError


class SplitError(StageError):
    """The held-out list or rule leaves too few training views, or names views that are not there."""


def holdout_split(names: list, every: int, listed: list | None = None):
    """Training and held-out view names: the listed names, else every ``every``-th view (0, n, 2n..)."""
    if listed:
        wanted = set(listed)
        missing = sorted(wanted - set(names))
        if missing:
            raise SplitError(f"held-out images not among the registered views: {', '.join(missing[:5])}")
        held = [n for n in names if n in wanted]
    elif every and every > 0 and len(names) > 2:
        held = names[::every]
    else:
        held = []
    train = [n for n in names if n not in set(held)]
    if len(train) < 2:
        raise SplitError(f"only {len(train)} training views after holding out {len(held)}; "
                         "lower rays.holdout_every or shorten the held-out list")
    return train, held


def read_holdout_file(path) -> list[str]:
    """The image names a --holdout file lists, one a line ('#' starts a comment line)."""
    p = Path(path)
    if not p.is_file():
        raise StageError(f"--holdout file {p} does not exist; give a text file with one image name per line")
    return [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def read_split(rays_dir) -> tuple[list[str], list[str]]:
    """(training names, held-out names) of a rays stage's folder."""
    split = json.loads((Path(rays_dir) / "split.json").read_text())
    return split["train"], split["holdout"]
