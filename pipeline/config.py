"""Typed configuration: the seven stage sections together, loaded and checked before any stage runs.

Each section's defaults live beside its stage (``stages/<name>/config.py``); presets in configs/*.yaml
override them, then extra files, then ``--set`` overrides. Every key, type and choice is checked here,
when the config loads: a typo or a value outside a ``Literal``'s choices fails before the first stage
runs, naming the key and what it allows. A stage reads exactly one section (``cfg.sfm``, ``cfg.rays``,
...) and only that section's artifact keys go into its cache key (``key_dict``), so a changed plot
setting elsewhere, or a chunk size, never reruns SfM.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from stages.depth.config import DepthConfig
from stages.fuse.config import FuseConfig
from stages.mesh.config import MeshConfig
from stages.mvs.config import MvsConfig
from stages.nerf.config import NerfConfig
from stages.rays.config import RaysConfig
from stages.sfm.config import SfmConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A configuration file or override names an unknown key or a value of the wrong type."""


class ConfigWarning(UserWarning):
    """A config names a key by its old name (still read), or one that is no longer used."""


RENAMED: dict[str, str | None] = {
    "rays.chunk_rays": None,
    # the held-out split moved to the rays stage (issue 37: the stereo before the field must know it)
    "nerf.holdout_every": "rays.holdout_every",
    # the plane sweep became the mvs stage, before the field (issue 37)
    "depth.sweep_step_px": "mvs.step_px",
    "depth.sweep_coarse_factor": "mvs.coarse_factor",
    "depth.sweep_aggregate_radius": "mvs.aggregate_radius",
    "depth.sweep_min_score": "mvs.min_score",
    "depth.texture_noise_factor": "mvs.texture_noise_factor",
    "depth.max_pixels_across_box": "mvs.max_pixels_across_box",
    # mesh VERSION 23: the plane keys nested under mesh.planes
    "mesh.flatten_planes": "mesh.planes.flatten",
    "mesh.plane_tolerance_voxels": "mesh.planes.tolerance_voxels",
    "mesh.plane_max_angle_deg": "mesh.planes.max_angle_deg",
    "mesh.plane_min_area_fraction": "mesh.planes.min_area_fraction",
    "mesh.plane_square_deg": "mesh.planes.square_deg",
    "mesh.plane_square_photo_deg": "mesh.planes.square_photo_deg",
    "mesh.plane_square_photo_ncc": "mesh.planes.square_photo_ncc",
    "mesh.plane_relief_voxels": "mesh.planes.relief_voxels",
    "mesh.plane_relief_photo_ncc": "mesh.planes.relief_photo_ncc",
    "mesh.planes_from_points": "mesh.planes.from_points",
    "mesh.plane_snap_passes": "mesh.planes.snap_passes",
    "mesh.planes_photometric": "mesh.planes.photometric",
    "mesh.plane_photo_reach": "mesh.planes.photo_reach",
    "mesh.plane_photo_span_voxels": "mesh.planes.photo_span_voxels",
    "mesh.plane_photo_tilt_deg": "mesh.planes.photo_tilt_deg",
}
"""Keys that moved, old dotted name -> new one (None: no longer used, ignored). The old name is still
read, with a warning that names the new one; both at once is an error naming both. A stage whose key
moved bumps its VERSION."""


@dataclass
class Config:
    seed: int = 0
    """Global random seed."""
    device: typing.Literal["auto", "cpu", "cuda"] = "auto"
    """'auto' (CUDA when available, else CPU), 'cpu' or 'cuda'."""
    sfm: SfmConfig = field(default_factory=SfmConfig)
    rays: RaysConfig = field(default_factory=RaysConfig)
    mvs: MvsConfig = field(default_factory=MvsConfig)
    nerf: NerfConfig = field(default_factory=NerfConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)


def _check_type(value, tp, where: str):
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if isinstance(value, bool) or value not in allowed:  # (True == 1: a bool is never a choice)
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, allowed))}")
        return value
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is float and isinstance(value, str):
        try:  # YAML 1.1 reads "1e-4" (no dot) as a string
            return float(value)
        except ValueError:
            pass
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
    try:
        return dataclasses.replace(obj, **changes)
    except ValueError as e:  # a section's own check (__post_init__) of a value in range
        raise ConfigError(f"{where or 'config'}: {e}") from None


def _renamed(data: dict, source: str) -> dict:
    """``data`` with every old key of RENAMED moved to its new name (warned), or dropped if unused."""
    import copy
    import warnings

    data = copy.deepcopy(data)
    for old, new in RENAMED.items():
        *parents, leaf = old.split(".")
        node = data
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if not isinstance(node, dict) or leaf not in node:
            continue
        value = node.pop(leaf)
        if new is None:
            warnings.warn(f"{source}: config key '{old}' is no longer used (it changed nothing); remove it",
                          ConfigWarning, stacklevel=3)
            continue
        *new_parents, new_leaf = new.split(".")
        target = data
        for p in new_parents:
            target = target.setdefault(p, {})
        if new_leaf in target:
            raise ConfigError(f"{source}: both '{old}' and its new name '{new}' are given; keep '{new}' only")
        target[new_leaf] = value
        warnings.warn(f"{source}: config key '{old}' is now '{new}'; read as '{new}'", ConfigWarning, stacklevel=3)
    return data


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


def _read_yaml(path: Path) -> dict:
    """A config file as plain data: yaml.safe_load builds no Python objects, whatever the file says."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not a plain YAML config ({str(e).splitlines()[0]}); fix or remove it") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror})") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a mapping of sections, not {type(data).__name__}")
    return data or {}


def preset_path(preset: str) -> Path:
    """A preset's file: a name in configs/ (``cad``, ``bench/nerf``) or a path."""
    path = Path(preset)
    if not path.suffix:
        path = CONFIG_DIR / f"{preset}.yaml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
        raise ConfigError(f"preset '{preset}' not found (known presets: {known})")
    return path


def preset_overrides(preset: str) -> list[str]:
    """A preset file as ``section.key=value`` overrides (values in YAML's flow style), for presets that
    apply each key unless the user set it (``--cad``, the bench's methods)."""
    out = []

    def walk(node: dict, prefix: str):
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            else:
                out.append(f"{prefix}{key}=" + yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("\n...").strip())
    walk(_read_yaml(preset_path(preset)), "")
    return out


def load_config(preset: str | None = "balanced", files: typing.Sequence[Path] = (),
                overrides: typing.Sequence[str] = ()) -> Config:
    """Defaults, then the preset (a name in configs/ or a path), then extra files, then overrides."""
    cfg = Config()
    sources: list[tuple[str, dict]] = []
    if preset:
        path = preset_path(preset)
        sources.append((str(path), _read_yaml(path)))
    for f in files:
        sources.append((str(f), _read_yaml(Path(f))))
    for o in overrides:
        sources.append((f"--set {o}", parse_override(o)))
    for name, data in sources:
        try:
            cfg = merge(cfg, _renamed(data, name))
        except ConfigError as e:
            raise ConfigError(f"{name}: {e}") from None
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def key_dict(section) -> dict:
    """The section's fields that change an artifact: what goes into its stage's cache key (the fields
    made with ``stages.base.not_in_key`` are left out)."""
    full = dataclasses.asdict(section)
    return {f.name: key_dict(getattr(section, f.name)) if dataclasses.is_dataclass(getattr(section, f.name))
            else full[f.name] for f in dataclasses.fields(section) if f.metadata.get("in_key", True)}


def save_config(cfg: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
