"""Stage folders, manifests and the workspace lock.

A stage's artifacts live in ``OUT/<stage>/`` with a ``manifest.json`` that holds its cache key and
the size (and, for small files, the sha256) of every file it wrote. The folder is built under a
temporary name and renamed into place only when complete, so a crash or Ctrl-C never leaves a
half-written stage where a later run would trust it.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path

MANIFEST = "manifest.json"
HASH_LIMIT_BYTES = 1 << 30
"""Artifacts up to this size are hashed whole (about 1 s per GB here); larger ones by sampled blocks."""
SAMPLED_BLOCKS = 64


class LockError(RuntimeError):
    """Another run holds the workspace."""


def stable_hash(obj) -> str:
    """sha256 of a JSON-serialisable object with sorted keys (floats by repr)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def file_sampled_sha256(path: Path, blocks: int = SAMPLED_BLOCKS, block: int = 1 << 20) -> str:
    """sha256 of ``blocks`` evenly spaced 1 MB blocks (first and last included) and the size: catches
    truncation, overwrites and most corruption of a multi-GB ray file without reading all of it."""
    size = Path(path).stat().st_size
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        for k in range(blocks):
            f.seek(max(0, (size - block) * k // max(blocks - 1, 1)))
            h.update(f.read(block))
    return h.hexdigest()


def stage_key(name: str, version: int, section: dict, upstream: dict[str, str], extra: dict | None = None) -> str:
    return stable_hash({"stage": name, "version": version, "config": section,
                        "upstream": upstream, "extra": extra or {}})


def _inventory(folder: Path) -> dict:
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            rel = p.relative_to(folder).as_posix()
            size = p.stat().st_size
            entry = {"size": size}
            if size <= HASH_LIMIT_BYTES:
                entry["sha256"] = file_sha256(p)
            else:
                entry["sampled_sha256"] = file_sampled_sha256(p)
            files[rel] = entry
    return files


def read_manifest(folder: Path) -> dict | None:
    """The manifest of a complete, intact stage folder, or None (missing, corrupt or tampered)."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        files = manifest["files"]
        for rel, entry in files.items():
            p = folder / rel
            if not p.is_file() or p.stat().st_size != entry["size"]:
                return None
            if "sha256" in entry and file_sha256(p) != entry["sha256"]:
                return None
            if "sampled_sha256" in entry and file_sampled_sha256(p) != entry["sampled_sha256"]:
                return None
        return manifest
    except (OSError, ValueError, KeyError, TypeError):
        return None


def tmp_dir_for(workspace: Path, stage: str) -> Path:
    return workspace / f".tmp-{stage}-{os.getpid()}"


def commit_stage(tmp: Path, final: Path, manifest: dict) -> dict:
    """Write the manifest into ``tmp`` and move it to ``final`` (replacing an old folder)."""
    manifest = dict(manifest, files=_inventory(tmp))
    text = json.dumps(manifest, indent=2, sort_keys=True, default=str)
    with open(tmp / MANIFEST, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    old = final.with_name(f".old-{final.name}-{os.getpid()}")
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)
    return manifest


def clean_stale(workspace: Path) -> None:
    """Remove temporary folders left by runs that died (only called while holding the lock)."""
    for p in workspace.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in workspace.glob(".old-*"):
        shutil.rmtree(p, ignore_errors=True)


class WorkspaceLock:
    """An exclusive flock on ``OUT/.lock``; the OS releases it if the process dies."""

    def __init__(self, workspace: Path):
        self.path = Path(workspace) / ".lock"
        self.fd = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(self.fd, 64, 0).decode().strip() or "unknown"
            except OSError:
                holder = "unknown"
            os.close(self.fd)
            self.fd = None
            raise LockError(f"another run (pid {holder}) is using the workspace {self.path.parent}; "
                            "wait for it to finish or choose another --out folder") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, str(os.getpid()).encode(), 0)
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
        return False
