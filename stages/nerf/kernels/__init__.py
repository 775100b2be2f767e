"""Fused C++ kernels for the grid field (trilinear reads and their backward, the whole march-and-composite
render and its backward, the row-sparse Adam step),
compiled once with g++ at install time (`make` runs ``python -m stages.nerf.kernels``) into the virtual
environment, and loaded from there.

The pure-torch code in ``stages/nerf/grid.py`` stays the reference: tests/stages/nerf/test_kernels.py checks these
against it, CUDA tensors always take it, and so does any machine where the build fails (the reason is
in the nerf stage's log and its report, ``kernels``). ``PIPELINE_KERNELS=torch`` forces it.

On an x86-64 CPU with AVX2 (as torch detects it) the build uses AVX2: the same bits as the baseline
build (no fused multiply-add is allowed, so every operation rounds as before), 1.16x the training step
(docs/notes). The flags are part of torch's build hash, so a virtual environment moved to a CPU
without AVX2 rebuilds for it instead of crashing on an illegal instruction.
"""
from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

SOURCES = [Path(__file__).with_name(n) for n in ("grid_ops.cpp", "render_ops.cpp")]
_state: dict = {}


def build_dir() -> Path:
    return Path(sys.prefix) / "pipeline-kernels"


def isa_flags() -> list[str]:
    """Compiler flags for the instruction set this CPU runs, beyond x86-64's SSE2 baseline."""
    import platform

    import torch

    if platform.machine().lower() not in ("x86_64", "amd64"):
        return []
    if os.environ.get("PIPELINE_KERNELS_ISA", "").lower() == "baseline":
        return []
    if torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        # -mavx2 without -mfma, and no contraction: a * b + c stays two roundings, as in the torch path
        return ["-mavx2", "-ffp-contract=off"]
    return []


STALE_LOCK_S = 600.0
"""A build lock older than this (a build takes about a minute) was left by a build that was killed."""


def _clear_stale_lock(out: Path) -> None:
    """torch's extension builder waits, without a word and for ever, while its ``lock`` file exists; a
    build interrupted by Ctrl-C or a timeout leaves it behind, and every later run would hang at import."""
    import time

    lock = out / "lock"
    try:
        if time.time() - lock.stat().st_mtime > STALE_LOCK_S:
            lock.unlink()
            print(f"grid kernels: removed a stale build lock ({lock}) left by an interrupted build", file=sys.stderr)
    except FileNotFoundError:
        pass


def load(verbose: bool = False):
    """The compiled module, or None (with the reason in ``status()``)."""
    if "module" in _state:
        return _state["module"]
    _state["module"], _state["why"] = None, ""
    if os.environ.get("PIPELINE_KERNELS", "").lower() == "torch":
        _state["why"] = "PIPELINE_KERNELS=torch"
        return None
    try:
        from torch.utils import cpp_extension

        out = build_dir()
        out.mkdir(parents=True, exist_ok=True)
        _clear_stale_lock(out)
        isa = isa_flags()
        _state["module"] = cpp_extension.load(
            name="pipeline_grid_ops", sources=[str(p) for p in SOURCES],
            extra_include_paths=[str(SOURCES[0].parent)], build_directory=str(out),
            extra_cflags=["-O3", "-fno-math-errno", "-fopenmp"] + isa, extra_ldflags=["-fopenmp"], verbose=verbose)
        _state["why"] = f"compiled{' for AVX2' if isa else ''} ({out})"
    except Exception as e:  # no compiler, no headers, read-only prefix: the torch path still works
        last = str(e).strip().splitlines()[-1][:200] if str(e).strip() else ""
        _state["why"] = f"not available ({type(e).__name__}: {last})"
    return _state["module"]


@contextlib.contextmanager
def pure_torch():
    """Within: every grid op takes the pure-torch reference path (for comparing the two)."""
    load()
    saved = _state["module"]
    _state["module"] = None
    try:
        yield
    finally:
        _state["module"] = saved


def status() -> str:
    load()
    return ("fused C++ " if _state["module"] is not None else "pure torch: ") + _state["why"]


def main() -> int:
    mod = load(verbose="-v" in sys.argv)
    print(f"grid kernels: {status()}")
    return 0 if mod is not None else 1


if __name__ == "__main__":
    sys.exit(main())
