"""Typed configuration: every default lives here, presets in configs/*.yaml override them.

A stage reads exactly one section (``cfg.sfm``, ``cfg.rays``, ...) and that section alone goes into
its cache key, so a changed plot setting elsewhere never reruns SfM.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A configuration file or override names an unknown key or a value of the wrong type."""


@dataclass
class SfmConfig:
    max_image_side: int = 1600
    """Photos larger than this (pixels, longest side) are downscaled before feature extraction."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model shared by the photos of one camera."""
    share_intrinsics: bool = True
    """Photos of one camera (same size and EXIF make/model, or no EXIF) share one intrinsics model."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    exhaustive_max_images: int = 60
    """Exhaustive matching up to this many images, sequential matching above it."""
    sequential_overlap: int = 10
    """Neighbours matched per image in sequential matching."""
    mapper: str = "incremental"
    """'incremental' (COLMAP's default) or 'global' (COLMAP's global mapper, GLOMAP)."""
    refine_principal_point: str = "auto"
    """'auto': map with the principal point fixed, then refine it in a final bundle adjustment when
    the field of view is at least ``pp_refine_min_fov_deg`` (measured here: fountain-P11 0.47 -> 0.36 deg,
    Herz-Jesus 0.59 -> 0.21 deg; the narrow 24 deg temple gets worse, 0.76 -> 3.4 deg, as the principal
    point and the rotation trade off). 'always' or 'never' force it."""
    pp_refine_min_fov_deg: float = 40.0
    """Narrowest horizontal field of view at which 'auto' refines the principal point."""
    min_num_matches: int = 15
    """Fewest verified matches for an image pair to count."""
    min_registered_fraction: float = 0.5
    """Fail the stage if fewer than this fraction of photos register."""
    seed: int = 0
    """Random seed for COLMAP's RANSAC and mapper (deterministic results on the CPU)."""
    num_threads: int = -1
    """Threads for extraction, matching and mapping (-1: all cores)."""


@dataclass
class RaysConfig:
    downscale: int = 1
    """Integer factor by which undistorted images are shrunk before rays are made (1: full size)."""
    bounds_percentile: float = 2.0
    """Sparse points outside [p, 100-p] percentiles per axis are ignored for the object box."""
    min_track_length: int = 3
    """Sparse points seen by fewer images are ignored for bounds."""
    box_margin: float = 0.1
    """Object box grown by this fraction of its size on every side."""
    near_far_percentile: float = 1.0
    """Per-image near/far from the [p, 100-p] percentiles of the depths of the points the image sees."""
    near_far_margin: float = 0.25
    """near *= 1 - margin, far *= 1 + margin."""
    scene_radius: float = 1.0
    """The object box is scaled so that its largest half-extent equals this (normalised units)."""
    visual_hull_resolution: int = 64
    """Voxels per axis for the masks' visual hull (when masks exist)."""
    chunk_rays: int = 262144
    """Rays per chunk when writing the ray bundle."""


@dataclass
class Config:
    seed: int = 0
    """Global random seed."""
    device: str = "auto"
    """'auto' (CUDA when available, else CPU), 'cpu' or 'cuda'."""
    sfm: SfmConfig = field(default_factory=SfmConfig)
    rays: RaysConfig = field(default_factory=RaysConfig)


def _check_type(value, tp, where: str):
    origin = typing.get_origin(tp)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool):
        if not isinstance(value, tp) or (tp is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (object,)
        return [(_check_type(v, inner, where) if inner is not object else v) for v in value]
    return value


def merge(obj, data: dict, where: str = ""):
    """Return a copy of dataclass ``obj`` with ``data`` merged in; unknown keys are an error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            raise ConfigError(f"unknown config key '{path}' (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value or {}, path)
        else:
            changes[key] = _check_type(value, hints[key], path)
    return dataclasses.replace(obj, **changes)


def parse_override(text: str) -> dict:
    """'rays.downscale=2' -> {'rays': {'downscale': 2}} (value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' is not of the form section.key=value")
    key, value = text.split("=", 1)
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = yaml.safe_load(value)
    return out


def load_config(preset: str | None = "balanced", files: typing.Sequence[Path] = (),
                overrides: typing.Sequence[str] = ()) -> Config:
    """Defaults, then the preset (a name in configs/ or a path), then extra files, then overrides."""
    cfg = Config()
    sources: list[tuple[str, dict]] = []
    if preset:
        path = Path(preset)
        if not path.suffix:
            path = CONFIG_DIR / f"{preset}.yaml"
        if not path.exists():
            known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
            raise ConfigError(f"preset '{preset}' not found (known presets: {known})")
        sources.append((str(path), yaml.safe_load(path.read_text()) or {}))
    for f in files:
        sources.append((str(f), yaml.safe_load(Path(f).read_text()) or {}))
    for o in overrides:
        sources.append((f"--set {o}", parse_override(o)))
    for name, data in sources:
        try:
            cfg = merge(cfg, data)
        except ConfigError as e:
            raise ConfigError(f"{name}: {e}") from None
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def save_config(cfg: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
