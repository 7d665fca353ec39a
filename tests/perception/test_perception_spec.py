"""Feature spec grammar, the registry, composition, and the [perception] config section."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from rtdom.perception.config import PerceptionConfig
from rtdom.perception.spec import FEATURES, build_feature_set, parse_spec
from rtdom.schema import ConfigError, build, describe, to_dict


def test_parse_spec_forms() -> None:
    assert parse_spec("centroid").name == "centroid"
    s = parse_spec(" distance( 0 , 1 ) ")
    assert (s.name, s.args, s.kwargs) == ("distance", (0, 1), ())
    s = parse_spec("surface_variation(k=12, per_point=true)")
    assert s.kwargs == (("k", 12), ("per_point", True))
    s = parse_spec("how(response=abs, gamma=0.75)")
    assert s.kwargs == (("response", "abs"), ("gamma", 0.75))
    assert str(parse_spec("distance(0, 1)")) == "distance(0,1)"
    for bad in ("", "dist ance", "how(k=1, 2)", "fpfh(bins=1, bins=2)", "how(x=@)"):
        with pytest.raises(ValueError, match="feature spec"):
            parse_spec(bad)


@pytest.mark.parametrize(
    ("specs", "dim"),
    [
        (["centroid", "distance(0,1)"], 4),  # rolled towel
        (["centroid", "surface_variation"], 4),  # plastic sheet
        (["positions"], 12),  # 4 markers
        (["distances"], 6),
        (["surface_variation(per_point=true)"], 4),
        (["fpfh(bins=135)"], 135),  # towel folding
        (["how"], 768),
        (["hog"], 1260),
        (["color_hist"], 512),
        (["how", "hog"], 2028),
        (["color_hist(bins=4)", "how(orientations=2)"], 64 + 384),
    ],
)
def test_composed_dimensions(specs: list[str], dim: int) -> None:
    fs = build_feature_set(PerceptionConfig(), specs)
    assert fs.dim == dim
    assert sum(s.stop - s.start for s in fs.slices.values()) == dim


def test_unknown_names_and_keywords_list_the_valid_ones() -> None:
    cfg = PerceptionConfig()
    with pytest.raises(ValueError, match="valid: centroid, color_hist, distance, distances, fpfh"):
        build_feature_set(cfg, ["centroids"])
    with pytest.raises(ValueError, match=r"unknown keyword 'kk' \(valid: k, per_point, radius\)"):
        build_feature_set(cfg, ["surface_variation(kk=3)"])
    with pytest.raises(ValueError, match="missing j"):
        build_feature_set(cfg, ["distance(0)"])
    with pytest.raises(ValueError, match="fixed number of feedback points"):
        build_feature_set(cfg, ["positions"], n_points=None)
    with pytest.raises(ValueError, match="appears twice"):
        build_feature_set(cfg, ["centroid", "centroid"])
    with pytest.raises(ValueError, match="multiple of 3"):
        build_feature_set(cfg, ["fpfh(bins=100)"])
    with pytest.raises(ValueError, match="out of range for 4"):
        build_feature_set(cfg, ["distance(0,4)"])
    assert sorted(FEATURES) == [
        "centroid", "color_hist", "distance", "distances", "fpfh", "hog", "how",
        "midpoints", "positions", "surface_variation",
    ]  # fmt: skip


def test_mixed_point_and_image_features() -> None:
    from rtdom.perception.synthetic import SyntheticScene, default_wrinkles, render

    fs = build_feature_set(PerceptionConfig(), ["centroid", "color_hist(bins=2)"])
    assert fs.needs_points and fs.needs_image
    rgb = render(SyntheticScene(wrinkles=default_wrinkles()))[0]
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    r = fs.extract(points=pts, rgb=rgb)
    assert r.valid and r.values.shape == (11,)
    np.testing.assert_allclose(r.values[fs.slices["centroid"]], [0.75, 0.75, 0.25])
    assert "no feedback points" in fs.extract(rgb=rgb).reason


def test_config_defaults_build_and_roundtrip() -> None:
    cfg = build(PerceptionConfig, {})
    assert cfg == PerceptionConfig()
    assert build(PerceptionConfig, to_dict(cfg)) == cfg
    names = [row[0] for row in describe(PerceptionConfig)]
    assert "how.wavelengths_px" in names and "markers.colours_rgb" in names


def test_config_from_toml() -> None:
    text = """
features = ["centroid", "surface_variation(k=6)"]
working_scale = 4
[how]
wavelengths_px = [16.0, 32.0]
grid_cells_px = [80, 160]
[segmentation]
method = "colour_gmm"
[markers]
colours_rgb = [[255, 0, 0], [0, 255, 0], [0, 0, 255]]
"""
    cfg = build(PerceptionConfig, tomllib.loads(text), source="sheet.toml")
    assert cfg.features == ("centroid", "surface_variation(k=6)")
    assert cfg.markers.colours_rgb == ((255, 0, 0), (0, 255, 0), (0, 0, 255))
    assert cfg.how.wavelengths_px == (16.0, 32.0)
    assert build_feature_set(cfg).dim == 4
    assert build_feature_set(cfg, ["how"]).dim == 8 * (48 + 12)  # 2 wavelengths x 4 orientations


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"x.toml: features: unknown feature 'nope'"):
        build(PerceptionConfig, {"features": ["nope"]}, source="x.toml")
    with pytest.raises(ConfigError, match=r"features: feature spec how: grid_cells_px"):
        build(PerceptionConfig, {"features": ["how"], "how": {"grid_cells_px": [81]}})
    with pytest.raises(ConfigError, match=r"markers.colours_rgb\[0\]\[1\]: must be <= 255"):
        build(PerceptionConfig, {"markers": {"colours_rgb": [[0, 256, 0]]}})
    with pytest.raises(ConfigError, match=r"markers.colours_rgb: two markers share a colour"):
        build(PerceptionConfig, {"markers": {"colours_rgb": [[1, 2, 3], [1, 2, 3]]}})
    with pytest.raises(ConfigError, match=r"how.response: must be one of"):
        build(PerceptionConfig, {"how": {"response": "phase"}})
    with pytest.raises(ConfigError, match=r"segmentation.colour_levels: must be a power of two"):
        build(PerceptionConfig, {"segmentation": {"colour_levels": 24}})
    with pytest.raises(ConfigError, match=r"working_scale"):
        build(PerceptionConfig, {"working_scale": 7})
