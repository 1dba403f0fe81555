"""Parameter files: ROS 2 params format, and clear errors for bad values."""

import math

import pytest
import yaml

from piezo_scanner.core.config import load_params, read_yaml
from piezo_scanner.core.errors import ConfigError
from piezo_scanner.core.plant import axis_model_from_params, load_axis_model


def write_variant(tmp_path, drive, edit):
    """The shipped config of ``drive`` with ``edit(tree)`` applied, written to a temp file."""
    tree = read_yaml(f"config/{drive}.yaml")
    edit(tree["/**"]["ros__parameters"])
    path = tmp_path / "variant.yaml"
    path.write_text(yaml.safe_dump(tree))
    return str(path)


def test_shipped_files_are_ros2_params_with_dotted_names():
    p = load_params("config/voltage.yaml")
    assert p["plant.G_vv.k1"] == 1.6711e7  # '1.6711e7' is a float, as ROS 2's parser reads it
    assert p["drive"] == "voltage" and p["loop_rate_hz"] == 20000.0
    assert load_params("config/charge.yaml")["plant.G_qq.omega_sq"] == 2.9426e7


def test_node_section_overrides_wildcard(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    a: 1\n    b: 2\nplant_emulator:\n  ros__parameters:\n    b: "
        "3\n"
    )
    assert load_params(str(path), "plant_emulator") == {"a": 1, "b": 3}
    assert load_params(str(path)) == {"a": 1, "b": 2}


@pytest.mark.parametrize(
    "value,problem",
    [
        (-2.8488e7, "out of range"),
        (float("nan"), "not finite"),
        ("fast", "not a number"),
        (0.0, "out of range"),
    ],
)
def test_bad_omega_sq_is_named(tmp_path, value, problem):
    path = write_variant(
        tmp_path, "voltage", lambda t: t["plant"]["G_vv"].__setitem__("omega_sq", value)
    )
    with pytest.raises(ConfigError) as info:
        load_axis_model(path)
    msg = str(info.value)
    assert "plant.G_vv.omega_sq" in msg and problem in msg and "> 0" in msg


def test_missing_key_is_named(tmp_path):
    path = write_variant(tmp_path, "charge", lambda t: t["plant"]["G_dq"].pop("c2"))
    with pytest.raises(ConfigError, match=r"'plant\.G_dq\.c2': missing"):
        load_axis_model(path)


def test_infinite_value_and_bad_drive_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"plant\.G_vv\.d1.*not finite"):
        axis_model_from_params({**load_params("config/voltage.yaml"), "plant.G_vv.d1": math.inf})
    with pytest.raises(ConfigError, match=r"'drive'.*voltage \| charge"):
        axis_model_from_params({**load_params("config/voltage.yaml"), "drive": "current"})


def test_unreadable_files_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_params(str(tmp_path / "nope.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_params(str(bad))
    flat = tmp_path / "flat.yaml"
    flat.write_text("k1: 3\n")
    with pytest.raises(ConfigError, match="no '/\\*\\*'"):
        load_params(str(flat))
