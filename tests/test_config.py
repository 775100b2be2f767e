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
    assert cfg.mesh.target_faces == 20000 and cfg.mesh.flatten_planes is True
    mine = cad_sets(["mesh.flatten_planes=false", "mesh.target_faces=5000", "nerf.seed=3"])
    cfg = load_config("balanced", overrides=mine)
    assert cfg.mesh.target_faces == 5000 and cfg.mesh.flatten_planes is False and cfg.nerf.seed == 3
