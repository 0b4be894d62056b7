"""Configs: YAML + dotted overrides, validation messages, plain-YAML round trip."""

from __future__ import annotations

from dataclasses import replace

import pytest
import yaml

from invrender.config import Config, describe, load_config, parse_overrides, to_yaml
from invrender.errors import InvrenderError
from invrender.shading import DEFAULT_MODEL, RenderSettings


def test_defaults_and_overrides():
    cfg = load_config("configs/demo.yaml", ["fit.stop.max_steps=300", "render.views=12",
                                            "fit.render.texture.mip=none"])
    assert cfg.fit.stop.max_steps == 300 and cfg.render.views == 12
    assert cfg.fit.render.texture.mip == "none"
    assert cfg.material.model == DEFAULT_MODEL
    assert cfg.material.as_material().constants["k_s"] == 0.2
    # one set of render defaults: the fit and the viewer start from the same settings,
    # but for the frame of the normal map: the fit models Mitsuba 3's images (its
    # normalmap's face frame), the viewer draws a package in the frame it records
    fit_render = Config().fit.render
    assert fit_render.tangent_frame == "face"
    assert replace(fit_render, tangent_frame="vertex") == Config().view.render == RenderSettings()


def test_a_section_given_in_part_keeps_its_parents_defaults(tmp_path):
    """``fit.render`` defaults to the face frame (not RenderSettings' own default): a
    config or an override that sets other keys of the section keeps it, and
    ``invrender config`` shows it."""
    assert load_config("configs/demo.yaml").fit.render.tangent_frame == "face"  # sets supersample
    assert load_config(None, ["fit.render.supersample=1"]).fit.render.tangent_frame == "face"
    assert load_config(None, ["fit.render.tangent_frame=vertex"]).fit.render.tangent_frame \
        == "vertex"
    lines = [line for line in describe(Config) if "render.tangent_frame" in line]
    assert lines[0].startswith("fit.render.tangent_frame (str, default 'face')")
    assert lines[1].startswith("view.render.tangent_frame (str, default 'vertex')")


def test_override_values_are_yaml():
    d = parse_overrides(["a.b=1.5", "a.c=[1, 2]", "d=true", "e=text"])
    assert d == {"a": {"b": 1.5, "c": [1, 2]}, "d": True, "e": "text"}


def test_exponent_notation_reads_as_a_number(tmp_path):
    # YAML 1.1 reads 1e-3 (no dot) as a string: on the command line and in a file
    cfg = load_config("configs/demo.yaml", ["fit.priors.height_smoothness=1e-3",
                                            "fit.optim.lr=2E-2"])
    assert cfg.fit.priors.height_smoothness == 1e-3 and cfg.fit.optim.lr == 0.02
    path = tmp_path / "c.yaml"
    path.write_text("fit:\n  priors: {height_smoothness: 5e-4}\n")
    assert load_config(path).fit.priors.height_smoothness == 5e-4


@pytest.mark.parametrize("override, words", [
    ("fit.stepz=3", ["unknown config key 'fit.stepz'", "stop"]),
    ("fit.stop.max_steps=abc", ["'fit.stop.max_steps'", "integer"]),
    ("fit.stop.max_steps=1.5", ["'fit.stop.max_steps'", "integer"]),
    ("fit.stop.max_steps=-1", ["'fit.stop.max_steps'", ">= 0"]),
    ("fit.optim.lr=big", ["'fit.optim.lr'", "number"]),
    ("fit.optim.lr=.nan", ["'fit.optim.lr'", "NaN"]),
    ("fit.optim.lr=1e", ["'fit.optim.lr'", "number"]),
    ("fit.loss.kind=foo", ["'fit.loss.kind'", "one of"]),
    ("fit.render.texture.mip=cubic", ["'fit.render.texture.mip'", "one of"]),
    ("fit.render.background=[1, 2]", ["'fit.render.background'", "3 entries"]),
    ("fit.device=tpu", ["'fit.device'", "cuda"]),
    ("material.constants.k_s=2", ["'material'", "k_s", "[0, 1]"]),
    ("material.constants.eta=1.5", ["'material'", "eta", "constants"]),
    ("view.techniques=[nope]", ["'view.techniques'", "parallax"]),
    # keys of earlier releases name their new place
    ("fit.steps=3", ["'fit.steps'", "fit.stop.max_steps"]),
    ("fit.lr=0.1", ["'fit.lr'", "fit.optim.lr"]),
    ("fit.roughness_delay=0.1", ["'fit.roughness_delay'", "fit.optim.lobe_delay"]),
    ("fit.mip=none", ["'fit.mip'", "fit.render.texture.mip"]),
    ("fit.albedo_init=0.3", ["'fit.albedo_init'", "fit.init.values.albedo"]),
    ("fit.refine_cameras=true", ["'fit.refine_cameras'", "fit.geometry.refine_cameras"]),
    ("fit.loss=l1", ["'fit.loss'", "fit.loss.kind"]),
    ("material.k_s=0.5", ["'material.k_s'", "material.constants.k_s"]),
    ("view.supersample=1", ["'view.supersample'", "view.render.supersample"]),
    ("render.lights=[{position: [1, 2], intensity: [1, 1, 1]}]",
     ["'render.lights[0].position'", "3 entries"]),
    ("render.test_views=10", ["'render.test_views'", "< render.views"]),
    ("fit=3", ["'fit'", "mapping"]),
    ("nokey", ["key.sub=value"]),
])
def test_bad_values_are_one_line_errors(override, words):
    with pytest.raises(InvrenderError) as e:
        load_config("configs/demo.yaml", [override])
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(InvrenderError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("fit: [unclosed\n")
    with pytest.raises(InvrenderError, match="not valid YAML"):
        load_config(bad)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("3\n")
    with pytest.raises(InvrenderError, match="mapping"):
        load_config(scalar)


def test_resolved_config_is_plain_yaml_and_round_trips(tmp_path):
    cfg = load_config("configs/demo.yaml", ["fit.stop.max_steps=7",
                                            "fit.render.background=[0.1, 0.2, 0.3]"])
    text = to_yaml(cfg)
    assert "!!python" not in text
    data = yaml.safe_load(text)
    path = tmp_path / "c.yaml"
    path.write_text(text)
    again = load_config(path)
    assert again == cfg and data["fit"]["stop"]["max_steps"] == 7
    assert data["fit"]["render"]["background"] == [0.1, 0.2, 0.3]


def test_every_field_is_documented():
    lines = describe(Config)
    assert len(lines) > 30
    for line in lines:
        key, _, doc = line.partition("): ")
        assert doc.strip(), f"{key} has no documentation"
