"""Shared fixtures: small synthetic scenes rendered once per test session, real data when present."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from scenes.datasets import SHARED_DATA
from scenes.synth import SynthOptions, render_scene

ROOT = Path(__file__).resolve().parent.parent


@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    config.addinivalue_line("markers", "slow: longer cases, run by `make test-all` only")
    # Importing pycolmap installs glog's crash handler in place of pytest's faulthandler, and glog writes
    # into pytest's capture of fd 2, which dies with the process: a segfault in CI printed nothing but
    # "Segmentation fault". Import it first, then put faulthandler back (enable() alone keeps glog's
    # handler) on a copy of the real stderr, so that a crash names its test and line.
    import faulthandler
    import os

    try:
        import pycolmap  # noqa: F401
    except ImportError as e:
        venv_python = ROOT / ".venv" / "bin" / "python"
        if venv_python.exists() and not os.environ.get("NERF_PHOTOGRAMMETRY_REEXEC"):
            # `pytest` from another Python (a shell's default) where `make test` has made the venv: the same
            # run in the venv's Python, with the same arguments, from the same folder
            os.environ["NERF_PHOTOGRAMMETRY_REEXEC"] = "1"
            sys.stdout.flush()
            os.execv(str(venv_python), [str(venv_python), "-m", "pytest", *config.invocation_params.args])
        raise pytest.UsageError(f"{e}: this Python lacks the pinned packages. Run `make test` (it creates .venv "
                                "and installs requirements.txt), or .venv/bin/python -m pytest") from None

    faulthandler.disable()
    faulthandler.enable(file=os.dup(sys.stderr.fileno()), all_threads=True)


def small_options(**kw) -> SynthOptions:
    base = dict(views=16, width=320, height=240, supersample=2)
    base.update(kw)
    return SynthOptions(**base)


@pytest.fixture(scope="session")
def turntable(tmp_path_factory) -> Path:
    return render_scene("turntable", tmp_path_factory.mktemp("turntable"), small_options(), progress=False)


@pytest.fixture(scope="session")
def textureless(tmp_path_factory) -> Path:
    return render_scene("textureless", tmp_path_factory.mktemp("textureless"), small_options(views=10),
                        progress=False)


def _run_to_rays(tmp_path_factory, name: str, **inputs):
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct

    ws = tmp_path_factory.mktemp(name)
    return ws, reconstruct(RunInputs(**inputs), ws, load_config("tiny"), until="rays", log=lambda s: None)


@pytest.fixture(scope="session")
def turntable_run(turntable, tmp_path_factory):
    """The tiny pipeline run through `rays` on the turntable scene (shared, read-only for tests)."""
    return _run_to_rays(tmp_path_factory, "ws_turntable", image_dir=turntable / "images",
                        mask_dir=turntable / "masks", truth=turntable / "transforms.json")


@pytest.fixture(scope="session")
def turntable_posed_run(turntable, tmp_path_factory):
    """The tiny run through `rays` with the true (metric) cameras given as --poses."""
    return _run_to_rays(tmp_path_factory, "ws_turntable_posed", image_dir=turntable / "images",
                        mask_dir=turntable / "masks", poses=turntable / "transforms.json")


@pytest.fixture(scope="session")
def posed_full_run(turntable, turntable_posed_run, tmp_path_factory):
    """The whole tiny pipeline on the turntable with the true cameras (shared, read-only for tests)."""
    import shutil

    from pipeline.config import load_config
    from pipeline.runner import reconstruct

    ws = tmp_path_factory.mktemp("ws_e2e")
    shutil.copytree(turntable_posed_run[0], ws, dirs_exist_ok=True)
    run = posed_full_inputs(turntable)
    report = reconstruct(run, ws, load_config("tiny", overrides=POSED_FULL_SETS), log=lambda s: None)
    return ws, run, report


POSED_FULL_SETS = ["mesh.marker_size_mm=50"]


def posed_full_inputs(turntable):
    from pipeline.runner import RunInputs

    return RunInputs(image_dir=turntable / "images", mask_dir=turntable / "masks", poses=turntable / "transforms.json",
                     truth=turntable / "transforms.json", truth_mesh=turntable / "ground_truth.ply")


def shared_set(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data set {name} not found at {path} (../shared/data is absent on this machine)")
    return path
