"""Configuration loading: bad input fails before any compute with a message naming the key and what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mpsjax.config import SOURCE_TERMS, Config, ConfigError, load_config, to_yaml

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
LOBOVSKY = CONFIGS / "dam_break_lobovsky.yaml"
HYDROSTATIC = CONFIGS / "hydrostatic.yaml"
CONFIG_FILES = sorted(CONFIGS.glob("*.yaml"))


def _probe(name: str, x: float, y: float, **kw) -> dict:
    return {"name": name, "position": [x, y], **kw}


# (id, source, overrides, substrings the message must contain)
BAD = [
    ("unknown-top-level-key", {"foo": 1}, [], ["foo", "allowed keys", "particle_spacing", "probes"]),
    ("unknown-nested-key", {"pressure": {"sorce": "O-PND"}}, [], ["pressure.sorce", "allowed keys", "source"]),
    ("unknown-list-item-key", {"probes": {"pressure": [_probe("a", 0.0, 0.1, sise=0.01)]}}, [],
     ["probes.pressure.0.sise", "size"]),
    ("section-not-a-mapping", {"time": 0.1}, [], ["time", "mapping"]),
    ("dt-not-a-number", {"time": {"dt": "fast"}}, [], ["time.dt", "number", "fast"]),
    ("dt-bool-not-a-number", {"time": {"dt": True}}, [], ["time.dt", "number"]),
    ("enabled-not-a-bool", {"collision": {"enabled": 3}}, [], ["collision.enabled", "true or false", "3"]),
    ("layers-not-an-integer", {"tank": {"wall_layers": 1.5}}, [], ["tank.wall_layers", "integer"]),
    ("source-not-a-string", {"pressure": {"source": 1}}, [], ["pressure.source", "string"]),
    ("blocks-not-a-list", {"fluid": {"blocks": 3}}, [], ["fluid.blocks", "list"]),
    ("spacing-zero", {"particle_spacing": 0}, [], ["particle_spacing", "out of range", "> 0"]),
    ("spacing-negative", {"particle_spacing": -0.005}, [], ["particle_spacing", "out of range", "> 0"]),
    ("spacing-too-coarse", {"particle_spacing": 0.2}, [], ["particle_spacing", "must be <= 0.15"]),
    ("dt-zero", {"time": {"dt": 0.0}}, [], ["time.dt", "out of range", "> 0"]),
    ("float32-tolerance-too-tight", {"precision": "float32", "pressure": {"tolerance": 1e-8}}, [],
     ["pressure.tolerance", "float32", ">= 1e-5"]),
    ("unknown-gradient", {"pressure": {"gradient": "lsmps"}}, [], ["pressure.gradient", "minimum", "corrected"]),
    ("dt-negative", {"time": {"dt": -1.0e-4}}, [], ["time.dt", "out of range", "> 0"]),
    ("end-zero", {"time": {"end": 0}}, [], ["time.end", "out of range", "> 0"]),
    ("end-negative", {"time": {"end": -1.0}}, [], ["time.end", "out of range", "> 0"]),
    ("dt-equals-end", {"time": {"dt": 0.5, "end": 0.5, "output_every": 0.5}}, [], ["time.dt", "time.end"]),
    ("dt-above-end", {"time": {"dt": 2.0, "end": 1.0, "output_every": 2.0}}, [], ["time.dt", "time.end"]),
    ("output-below-dt", {"time": {"dt": 0.01, "output_every": 0.001}}, [], ["time.output_every", "time.dt"]),
    ("wall-layers-above-range", {"tank": {"wall_layers": 9}}, [], ["tank.wall_layers", "<= 4"]),
    ("kernel-radius-out-of-range", {"kernel": {"re_pnd": 1.0}}, [], ["kernel.re_pnd", "> 1.0", "<= 5.0"]),
    ("gamma-above-range", {"pressure": {"gamma": 2.0}}, [], ["pressure.gamma", "<= 1.0"]),
    ("fluid-beyond-right-wall", {"fluid": {"blocks": [[0.0, 0.0, 2.0, 0.3]]}}, [],
     ["fluid.blocks.0", "outside the tank", "[0, 1.61]", "[0, 0.6]"]),
    ("fluid-below-floor", {"fluid": {"blocks": [[0.0, -0.1, 0.6, 0.3]]}}, [], ["fluid.blocks.0", "outside the tank"]),
    ("fluid-above-walls", {"fluid": {"blocks": [[0.0, 0.0, 0.6, 0.3], [0.0, 0.3, 0.6, 0.9]]}}, [],
     ["fluid.blocks.1", "outside the tank"]),
    ("fluid-block-malformed", {"fluid": {"blocks": [[0.0, 0.0, 0.6]]}}, [], ["fluid.blocks.0", "[x0, y0, x1, y1]"]),
    ("fluid-blocks-empty", {"fluid": {"blocks": []}}, [], ["fluid.blocks", "at least one"]),
    ("unknown-source", {"pressure": {"source": "X"}}, [], ["pressure.source", "'X'", *SOURCE_TERMS]),
    ("unknown-source-lowercase", {"pressure": {"source": "p-pnd"}}, [], ["pressure.source", *SOURCE_TERMS]),
    ("unknown-precision", {"precision": "float16"}, [], ["precision", "float64", "float32"]),
    ("unknown-probe-method", {"probes": {"pressure": [_probe("a", 0.0, 0.1, method="mean")]}}, [],
     ["probes.pressure.0.method", "wall", "kernel"]),
    ("probe-inside-fluid", {"probes": {"pressure": [_probe("a", 0.8, 0.3)]}}, [],
     ["probes.pressure.0.position", "wall", "x = 0", "x = 1.61", "y = 0"]),
    ("probe-above-wall", {"probes": {"pressure": [_probe("a", 1.61, 0.003), _probe("b", 0.0, 0.7)]}}, [],
     ["probes.pressure.1.position", "wall"]),
    ("probe-beyond-floor", {"probes": {"pressure": [_probe("a", 2.0, 0.0)]}}, [],
     ["probes.pressure.0.position", "wall"]),
    ("probe-position-malformed", {"probes": {"pressure": [_probe("a", 0.0, 0.1) | {"position": [0.0]}]}}, [],
     ["probes.pressure.0.position", "[x, y]"]),
    ("probe-position-missing", {"probes": {"pressure": [{"name": "a"}]}}, [],
     ["probes.pressure.0.position", "required"]),
    ("unknown-reference-file", {"probes": {"pressure": [_probe("a", 1.61, 0.003, reference="nope.csv")]}}, [],
     ["probes.pressure.0.reference", "nope.csv", "mpsjax/data"]),
    ("duplicate-pressure-probes", {"probes": {"pressure": [_probe("P1", 1.61, 0.003), _probe("P1", 1.61, 0.015)]}},
     [], ["probes", "'P1'", "twice"]),
    ("duplicate-across-probe-kinds", {"probes": {"pressure": [_probe("h", 0.0, 0.1)],
                                                 "water_level": [{"name": "h", "x": 0.3}]}}, [],
     ["probes", "'h'", "twice"]),
    ("water-level-outside-tank", {"probes": {"water_level": [{"name": "h", "x": 2.0}]}}, [],
     ["probes.water_level.0.x", "[0, 1.61]"]),
    ("surge-front-needs-column-width", {"probes": {"surge_front": True}}, [], ["column_width", "surge_front"]),
    # overrides
    ("override-without-equals", None, ["time.dt"], ["time.dt", "KEY=VALUE"]),
    ("override-without-equals-file", LOBOVSKY, ["pressure.source:O-PND"], ["pressure.source:O-PND", "KEY=VALUE"]),
    ("override-unknown-top-level", None, ["nosuch=1"], ["nosuch", "allowed keys"]),
    ("override-unknown-nested", None, ["pressure.sorce=O-PND"], ["pressure.sorce", "allowed keys"]),
    ("override-unknown-nested-file", LOBOVSKY, ["pressure.sorce=O-PND"], ["pressure.sorce", "allowed keys"]),
    ("override-unknown-list-item-key", LOBOVSKY, ["probes.pressure.0.sise=0.004"],
     ["probes.pressure.0.sise", "allowed keys"]),
    ("override-list-index-out-of-range", LOBOVSKY, ["probes.pressure.9.size=0.004"],
     ["probes.pressure.9", "not an index"]),
    ("override-bad-value", None, ["time.dt=fast"], ["time.dt", "number"]),
    ("override-out-of-range", None, ["particle_spacing=0"], ["particle_spacing", "> 0"]),
    ("override-unknown-source", HYDROSTATIC, ["pressure.source=X"], ["pressure.source", *SOURCE_TERMS]),
    ("missing-file", CONFIGS / "no_such_case.yaml", [], ["no_such_case.yaml", "does not exist"]),
]


@pytest.mark.parametrize(("source", "overrides", "expected"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_config_raises_naming_key(source, overrides, expected):
    with pytest.raises(ConfigError) as info:
        load_config(source, overrides)
    msg = str(info.value)
    missing = [s for s in expected if s not in msg]
    assert not missing, f"message {msg!r} lacks {missing}"


def test_invalid_yaml_file(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("time: {dt: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(path)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(("override", "key"), [("tank.length=0.505", "tank.length"),
                                               ("tank.height=0.605", "tank.height")])
def test_tank_not_a_multiple_of_spacing(override, key):
    with pytest.raises(ConfigError) as info:  # l0 = 0.01 m; caught at load time, before any compute
        load_config(HYDROSTATIC, [override])
    msg = str(info.value)
    assert key in msg and "multiple" in msg and "particle_spacing" in msg and "0.01" in msg


# ------------------------------------------------------------------ valid input


def test_defaults_are_the_lobovsky_case():
    cfg = load_config(None)
    assert isinstance(cfg, Config)
    assert cfg == load_config(LOBOVSKY)
    assert cfg == load_config({})
    assert cfg.case == "dam_break_lobovsky" and cfg.pressure.source == "P-PND-DF"
    assert [p.name for p in cfg.probes.pressure] == ["P1", "P2", "P3", "P4"]


@pytest.mark.parametrize("path", CONFIG_FILES, ids=[p.name for p in CONFIG_FILES])
def test_every_config_file_loads(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert cfg == load_config(str(path))


@pytest.mark.parametrize("source", [None, *CONFIG_FILES], ids=["defaults", *[p.name for p in CONFIG_FILES]])
def test_to_yaml_round_trip(source):
    cfg = load_config(source)
    text = to_yaml(cfg)
    again = load_config(yaml.safe_load(text))
    assert again == cfg
    assert to_yaml(again) == text


def test_to_yaml_round_trip_non_defaults():
    cfg = load_config(HYDROSTATIC, ["column_width=0.5", "probes.surge_front=true", "pressure.source=O-PND",
                                    "precision=float32", "pressure.tolerance=1e-5", "collision.enabled=false",
                                    "probes.pressure.1.method=kernel"])
    assert load_config(yaml.safe_load(to_yaml(cfg))) == cfg


def test_override_dt():
    cfg = load_config(None, ["time.dt=1.0e-4"])
    assert cfg.time.dt == pytest.approx(1e-4)
    assert isinstance(cfg.time.dt, float)
    assert load_config(None, ["time.dt=0.0001"]) == cfg
    assert cfg == load_config({"time": {"dt": 1e-4}})


def test_override_dt_exponent_without_dot():
    assert load_config(None, ["time.dt=1e-4"]).time.dt == pytest.approx(1e-4)


def test_override_list_item_in_file():
    cfg = load_config(LOBOVSKY, ["probes.pressure.0.size=0.004"])
    assert cfg.probes.pressure[0].size == pytest.approx(0.004)
    base = load_config(LOBOVSKY)
    assert cfg.probes.pressure[0].name == "P1" and cfg.probes.pressure[1:] == base.probes.pressure[1:]


def test_override_list_item_of_defaults():
    cfg = load_config(None, ["probes.pressure.0.size=0.004"])
    assert cfg.probes.pressure[0].size == pytest.approx(0.004)


def test_override_into_scalar_is_a_config_error():
    with pytest.raises(ConfigError, match="time.dt"):
        load_config(HYDROSTATIC, ["time.dt.x=1"])


def test_several_overrides_apply_in_order():
    cfg = load_config(HYDROSTATIC, ["particle_spacing=0.05", "time.end=0.05", "time.end=0.1", "collision.enabled=false",
                                    "pressure.source=O-PND", "fluid.blocks.0.3=0.4", "probes.water_level.0.x=0.1"])
    assert cfg.particle_spacing == 0.05 and cfg.time.end == 0.1 and cfg.collision.enabled is False
    assert cfg.pressure.source == "O-PND" and cfg.fluid.blocks == [[0.0, 0.0, 0.5, 0.4]]
    assert cfg.probes.water_level[0].x == 0.1
    assert cfg.time.dt == load_config(HYDROSTATIC).time.dt


def test_overrides_do_not_mutate_the_input():
    data = {"time": {"dt": 1e-3, "end": 0.5}}
    load_config(data, ["time.dt=2.0e-3", "pressure.source=O-PND"])
    assert data == {"time": {"dt": 1e-3, "end": 0.5}}


def test_config_is_frozen():
    cfg = load_config(None)
    with pytest.raises(AttributeError):
        cfg.particle_spacing = 0.01  # type: ignore[misc]


def test_yaml_scientific_notation_without_a_dot_is_a_number(tmp_path):
    # YAML 1.1 reads 1e-10 as a string; a case file author means the number
    path = tmp_path / "case.yaml"
    path.write_text("pressure:\n  tolerance: 1e-10\n  compressibility: 4.5E-10\ntime:\n  dt: 2e-4\n")
    cfg = load_config(path)
    assert cfg.pressure.tolerance == 1e-10 and cfg.pressure.compressibility == 4.5e-10 and cfg.time.dt == 2e-4
    path.write_text("pressure:\n  tolerance: 1e-10x\n")
    with pytest.raises(ConfigError, match="pressure.tolerance: expected a number"):
        load_config(path)
