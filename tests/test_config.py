"""Configs: YAML + dotted overrides, validation messages, plain-YAML round trip."""

from __future__ import annotations

import pytest
import yaml

from invrender.config import Config, describe, load_config, parse_overrides, to_yaml
from invrender.errors import InvrenderError


def test_defaults_and_overrides():
    cfg = load_config("configs/demo.yaml", ["fit.steps=300", "render.views=12"])
    assert cfg.fit.steps == 300 and cfg.render.views == 12
    assert cfg.material.model == "lambert_ggx"


def test_override_values_are_yaml():
    d = parse_overrides(["a.b=1.5", "a.c=[1, 2]", "d=true", "e=text"])
    assert d == {"a": {"b": 1.5, "c": [1, 2]}, "d": True, "e": "text"}


@pytest.mark.parametrize("override, words", [
    ("fit.stepz=3", ["unknown config key 'fit.stepz'", "steps"]),
    ("fit.steps=abc", ["'fit.steps'", "integer"]),
    ("fit.steps=1.5", ["'fit.steps'", "integer"]),
    ("fit.steps=-1", ["'fit.steps'", ">= 0"]),
    ("fit.lr=big", ["'fit.lr'", "number"]),
    ("fit.loss=foo", ["'fit.loss'", "one of"]),
    ("material.k_s=2", ["'material.k_s'", "<= 1.0"]),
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
    cfg = load_config("configs/demo.yaml", ["fit.steps=7"])
    text = to_yaml(cfg)
    assert "!!python" not in text
    data = yaml.safe_load(text)
    path = tmp_path / "c.yaml"
    path.write_text(text)
    again = load_config(path)
    assert again == cfg and data["fit"]["steps"] == 7


def test_every_field_is_documented():
    lines = describe(Config)
    assert len(lines) > 30
    for line in lines:
        key, _, doc = line.partition("): ")
        assert doc.strip(), f"{key} has no documentation"
