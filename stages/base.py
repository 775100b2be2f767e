"""The stage protocol: what every stage package exposes, and what the runner hands it.

A stage is a package ``stages/<name>/`` whose ``__init__.py`` holds

- ``NAME``: the stage's name, also its folder in the workspace;
- ``VERSION``: an integer bumped whenever the stage's artifacts change for the same inputs;
- ``REQUIRES``: the upstream stages whose folders it reads;
- ``SECTION``: the config section it reads (that section, and nothing else, goes into its key);
- ``run(ctx: StageContext) -> dict``: writes its artifacts into ``ctx.out_dir`` and returns the
  figures the report shows;
- optionally ``key_extra(run: RunInputs) -> dict``: input identities beside the config (file hashes).

The runner (``pipeline/runner.py``) computes the cache key from these, runs ``run`` in a temporary
folder and renames it into place on success. A stage imports ``vision/`` and this module, never
``pipeline/``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol


class PipelineError(RuntimeError):
    """An error the user can act on; printed without a traceback."""


class StageError(PipelineError):
    """A stage could not produce its artifacts; the message says why and what to try."""


@dataclass
class RunInputs:
    """What the user handed in, beside the config."""

    image_dir: Path
    mask_dir: Path | None = None
    poses: Path | None = None
    truth: Path | None = None
    """Ground-truth transforms.json (synthetic scenes, benchmarks); used for evaluation only."""
    holdout: Path | None = None
    """Text file naming the images held out from NeRF training (one per line)."""
    truth_mesh: Path | None = None
    """Ground-truth mesh or point cloud in the frame of ``truth`` (evaluation only)."""


@dataclass
class StageContext:
    name: str
    config: Any
    """The stage's own config section (a dataclass)."""
    inputs: dict[str, Path]
    """Upstream stage folders by stage name."""
    out_dir: Path
    """Where the stage writes; a temporary folder moved into place on success."""
    run: RunInputs
    device: str = "cpu"
    log: Callable[[str], None] = print
    workspace: Path | None = None
    resume_dir: Path | None = None
    """Survives an interrupted run with the same key (checkpoints); removed when the stage commits."""


def not_in_key(default):
    """A config field that changes no artifact (a chunk size, a worker count, an evaluation setting): it
    is left out of its stage's cache key, so changing it reruns nothing."""
    return field(default=default, metadata={"in_key": False})


class Stage(Protocol):
    """What ``pipeline.runner`` expects of a stage module (see the module docstring)."""

    NAME: str
    VERSION: int
    REQUIRES: tuple[str, ...]
    SECTION: str

    def run(self, ctx: StageContext) -> dict: ...
