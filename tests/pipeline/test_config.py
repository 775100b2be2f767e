import pytest

from pipeline.config import CONFIG_DIR, ConfigError, load_config


def test_presets_load_and_differ():
    fast, balanced, quality = (load_config(p) for p in ("fast", "balanced", "quality"))
    assert fast.sfm.max_image_side < balanced.sfm.max_image_side < quality.sfm.max_image_side
    assert {p.stem for p in CONFIG_DIR.glob("*.yaml")} >= {"fast", "balanced", "quality", "tiny"}


def test_unknown_key_is_an_error_that_names_it(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("rays:\n  downscale: 2\n  donwscale_typo: 3\n")
    with pytest.raises(ConfigError, match=r"rays\.donwscale_typo"):
        load_config("balanced", files=[bad])
    with pytest.raises(ConfigError, match=r"unknown config key 'nerff'"):
        load_config("balanced", overrides=["nerff.steps=3"])


def test_wrong_type_and_override():
    with pytest.raises(ConfigError, match="sfm.max_image_side: expected int"):
        load_config("balanced", overrides=["sfm.max_image_side=big"])
    cfg = load_config("balanced", overrides=["rays.near_far_margin=0.5"])
    assert cfg.rays.near_far_margin == 0.5


def test_unknown_preset_lists_known():
    with pytest.raises(ConfigError, match="known presets: .*balanced"):
        load_config("turbo")


def test_cad_switch_sets_its_keys_unless_the_user_did():
    from pipeline.__main__ import cad_sets

    cfg = load_config("balanced", overrides=cad_sets([]))
    assert cfg.mesh.target_faces == 20000 and cfg.mesh.planes.flatten is True
    mine = cad_sets(["mesh.planes.flatten=false", "mesh.target_faces=5000", "nerf.seed=3"])
    cfg = load_config("balanced", overrides=mine)
    assert cfg.mesh.target_faces == 5000 and cfg.mesh.planes.flatten is False and cfg.nerf.seed == 3


def test_a_bad_choice_fails_at_load_naming_the_key_and_the_choices():
    with pytest.raises(ConfigError, match=r"mesh\.closing: 'grund' is not one of auto, holes, poisson"):
        load_config("balanced", overrides=["mesh.closing=grund"])
    with pytest.raises(ConfigError, match=r"nerf\.model: True is not one of auto, grid, vanilla, none"):
        load_config("balanced", overrides=["nerf.model=yes"])  # YAML reads 'yes' as true


def test_a_bad_choice_on_the_command_line_stops_before_the_first_stage(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    photos = tmp_path / "photos"
    photos.mkdir()
    out = subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", str(photos), "--out", str(tmp_path / "ws"),
                          "--set", "mesh.closing=grund"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "mesh.closing: 'grund' is not one of auto, holes, poisson" in out.stdout + out.stderr
    assert not (tmp_path / "ws" / "sfm").exists() and not (tmp_path / "ws" / "report.json").exists()


def test_keys_that_change_no_artifact_stay_out_of_the_cache_key():
    from pipeline.config import key_dict, to_dict

    a = load_config("tiny")
    b = load_config("tiny", overrides=["depth.chunk_rays=1024", "depth.ray_workers=2", "mesh.evaluation_threshold=0.5",
                                       "nerf.render_chunk=512", "nerf.checkpoint_every_s=5"])
    for section in ("depth", "mesh", "nerf"):
        assert key_dict(getattr(a, section)) == key_dict(getattr(b, section)), section
        assert to_dict(getattr(a, section)) != to_dict(getattr(b, section)), section
    c = load_config("tiny", overrides=["depth.min_opacity=0.4"])
    assert key_dict(c.depth) != key_dict(a.depth) and "chunk_rays" not in key_dict(a.depth)


def test_an_old_key_is_read_under_its_new_name_with_a_warning(monkeypatch, tmp_path):
    from pipeline import config

    monkeypatch.setitem(config.RENAMED, "mesh.old_units", "mesh.units")
    with pytest.warns(config.ConfigWarning, match=r"'mesh\.old_units' is now 'mesh\.units'"):
        assert load_config("balanced", overrides=["mesh.old_units=cm"]).mesh.units == "cm"
    both = tmp_path / "both.yaml"
    both.write_text("mesh:\n  old_units: cm\n  units: m\n")
    with pytest.raises(ConfigError, match=r"both 'mesh\.old_units' and its new name 'mesh\.units'"):
        load_config("balanced", files=[both])
    with pytest.warns(config.ConfigWarning, match=r"'rays\.chunk_rays' is no longer used"):
        load_config("balanced", overrides=["rays.chunk_rays=4096"])
