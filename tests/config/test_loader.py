"""Config loading: inherit_from, overrides, errors that name the key and the file."""

from pathlib import Path

import pytest
import yaml

from cokoslam.config import dump_config, load_config, shipped_config_names
from cokoslam.config.loader import parse_override
from cokoslam.config.schema import CokoConfig
from cokoslam.errors import ConfigError


def write(path: Path, data: dict | str) -> Path:
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def test_defaults_are_the_reference_values():
    cfg = load_config(None)
    assert cfg.tracking.iterations == 60 and cfg.tracking.w_color == 0.95
    assert cfg.mapping.new_submap_iterations == 1000 and cfg.mapping.ssim_weight == 0.2
    assert cfg.compaction.delta == 5e-4 and cfg.compaction.kappa == 0.95 and cfg.compaction.epsilon == 0.005
    assert cfg.registration.voxel_size == 0.02 and cfg.registration.ransac_iterations == 100_000


def test_inherit_from_chain_and_override_order(tmp_path):
    write(tmp_path / "base.yaml", {"tracking": {"iterations": 10, "w_color": 0.5}, "mapping": {"iterations": 7}})
    write(tmp_path / "mid.yaml", {"inherit_from": "base.yaml", "tracking": {"iterations": 20}})
    child = write(tmp_path / "child.yaml", {"inherit_from": "mid.yaml", "mapping": {"iterations": 9}})
    cfg = load_config(child, ["tracking.w_color=0.25", "agents=[0, 2]"])
    assert cfg.tracking.iterations == 20  # mid overrides base
    assert cfg.tracking.w_color == 0.25  # --set overrides files
    assert cfg.mapping.iterations == 9
    assert cfg.agents == [0, 2]


def test_unknown_key_names_key_and_file_with_suggestion(tmp_path):
    bad = write(tmp_path / "bad.yaml", {"tracking": {"iteratons": 3}})
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    msg = str(err.value)
    assert str(bad) in msg and "tracking.iteratons" in msg and "did you mean 'tracking.iterations'" in msg


def test_unknown_key_in_parent_file_names_the_parent(tmp_path):
    parent = write(tmp_path / "parent.yaml", {"mapping": {"lambda_colour": 1.0}})
    child = write(tmp_path / "child.yaml", {"inherit_from": "parent.yaml"})
    with pytest.raises(ConfigError, match=str(parent)):
        load_config(child)


def test_unknown_section_and_unknown_override(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'trackng'"):
        load_config(write(tmp_path / "a.yaml", {"trackng": {}}))
    with pytest.raises(ConfigError, match=r"--set mapping.nope=1: unknown key 'mapping.nope'"):
        load_config(None, ["mapping.nope=1"])


def test_bad_value_names_the_file_that_set_it(tmp_path):
    parent = write(tmp_path / "p.yaml", {"tracking": {"w_color": 3.0}})
    child = write(tmp_path / "c.yaml", {"inherit_from": "p.yaml", "mapping": {"iterations": 5}})
    with pytest.raises(ConfigError) as err:
        load_config(child)
    assert str(parent) in str(err.value) and "tracking.w_color" in str(err.value)
    with pytest.raises(ConfigError, match=r"--set tracking.iterations=many"):
        load_config(None, ["tracking.iterations=many"])


def test_cross_field_validation():
    with pytest.raises(ConfigError, match="compaction"):
        load_config(None, ["compaction.start=0.9", "compaction.end=0.5"])
    with pytest.raises(ConfigError, match="agents"):
        load_config(None, ["agents=[1, 1]"])


def test_cycles_missing_parent_and_bad_yaml(tmp_path):
    write(tmp_path / "a.yaml", {"inherit_from": "b.yaml"})
    write(tmp_path / "b.yaml", {"inherit_from": "a.yaml"})
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config(write(tmp_path / "c.yaml", {"inherit_from": "missing.yaml"}))
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(write(tmp_path / "d.yaml", "tracking: [unclosed"))
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(write(tmp_path / "e.yaml", {"tracking": 5}))


def test_parse_override_values():
    assert parse_override("a.b=3") == ("a.b", 3)
    assert parse_override("x=null") == ("x", None)
    assert parse_override("d.resize=[160, 120]") == ("d.resize", [160, 120])
    with pytest.raises(ConfigError):
        parse_override("novalue")


def test_shipped_configs_load_and_round_trip(tmp_path):
    names = shipped_config_names()
    assert {"synthetic", "replica_multiagent", "aria_multiagent", "tum", "icl"} <= set(names)
    for name in names:
        cfg = load_config(name)
        text = dump_config(cfg, tmp_path / f"{name}.yaml")
        # The dumped, resolved config loads back to the same values.
        again = CokoConfig.model_validate(yaml.safe_load(text))
        assert again == cfg
        assert load_config(tmp_path / f"{name}.yaml") == cfg
    assert load_config("aria_multiagent").tracking.iterations == 200
    assert load_config("synthetic").dataset.resize == (320, 240)


def test_unknown_config_name_lists_shipped():
    with pytest.raises(ConfigError, match="shipped: .*synthetic"):
        load_config("no_such_config")


@pytest.mark.parametrize("key", ["transport.endpoint", "merge.use_keyframe_images"])
def test_a_removed_key_still_loads_with_one_warning_line(tmp_path, caplog, key):
    section, name = key.split(".")
    old = write(tmp_path / "config.yaml", {section: {name: "x"}, "seed": 3})
    cfg = load_config(old)
    assert cfg.seed == 3 and name not in cfg.model_dump()[section]
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and str(old) in warnings[0] and f"'{key}' is no longer a setting" in warnings[0]
    assert "\n" not in warnings[0]
    cfg = load_config(None, [f"{key}=1"])  # --set too
    assert name not in cfg.model_dump()[section]
