"""Parameter files: the shipped one loads, bad ones fail with one message."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.config.loader import CONFIG_DIR, ConfigError, load_heli_params

BASE = yaml.safe_load((CONFIG_DIR / "ikarus_eco.yaml").read_text())


def test_shipped_parameters_load_and_hover_inside_limits(params):
    assert params.mass_kg == pytest.approx(1.4)
    u = params.hover_input
    assert (params.limits.lower < u).all() and (u < params.limits.upper).all()


def _write(tmp_path: Path, data: object) -> Path:
    p = tmp_path / "heli.yaml"
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def _with(path: tuple[str, ...], value: object) -> dict:
    data = yaml.safe_load(yaml.safe_dump(BASE))
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()

# (case, document, exact message after "<file>: ")
CASES = [
    ("mass zero", _with(("mass_kg",), 0.0), "mass_kg: must be a finite number > 0 (got 0.0)"),
    ("mass negative", _with(("mass_kg",), -1.4), "mass_kg: must be a finite number > 0 (got -1.4)"),
    ("mass missing", _with(("mass_kg",), _DELETE), "mass_kg: missing required key"),
    ("mass a string", _with(("mass_kg",), "heavy"), "mass_kg: must be a number, got a string ('heavy')"),
    (
        "unknown key",
        {**BASE, "masss_kg": 1.0},
        "masss_kg: unknown key (known keys here: control_point_m, drag_nspm, gravity_mps2, inertia_kgm2, limits, "
        "main_rotor_offset_m, mass_kg, name, schema, tail_arm_m, torque_coeff_m)",
    ),
    (
        "inertia zero",
        _with(("inertia_kgm2", "xx"), 0.0),
        "inertia_kgm2: must be positive definite (principal moments [0.0, 0.015, 0.018])",
    ),
    (
        "inertia negative",
        _with(("inertia_kgm2", "yy"), -0.018),
        "inertia_kgm2: must be positive definite (principal moments [-0.018, 0.0095, 0.015])",
    ),
    (
        "inertia triangle",
        _with(("inertia_kgm2", "zz"), 0.05),
        "inertia_kgm2: principal moments violate the triangle inequality: no rigid body has them",
    ),
    (
        "inertia unknown key",
        _with(("inertia_kgm2", "xxx"), 1.0),
        "inertia_kgm2.xxx: unknown key (known keys here: xx, xy, xz, yy, yz, zz)",
    ),
    (
        "limits inverted",
        _with(("limits", "main_thrust_n"), [25.0, 0.0]),
        "limits.main_thrust_n: limits inverted: min 25.0 must be below max 0.0",
    ),
    (
        "limits too short",
        _with(("limits", "roll_moment_nm"), [1.5]),
        "limits.roll_moment_nm: must be a list of 2 numbers, got a list of 1",
    ),
    (
        "cannot hover",
        _with(("limits", "main_thrust_n"), [0.0, 10.0]),
        "limits.main_thrust_n: hover needs 13.71, outside the limits [0.0, 10.0]",
    ),
    (
        "pushing rotor",
        _with(("limits", "main_thrust_n"), [-5.0, 25.0]),
        "limits.main_thrust_n: a main rotor cannot push down: min must be >= 0",
    ),
    ("tail arm zero", _with(("tail_arm_m",), 0.0), "tail_arm_m: must be a finite number > 0 (got 0.0)"),
    ("negative drag", _with(("drag_nspm", "z"), -0.1), "drag_nspm.z: must be a finite number >= 0 (got -0.1)"),
    ("wrong schema", _with(("schema",), "heli/2"), "schema: must be one of heliform/heli-params/1; got 'heli/2'"),
    ("a list at the top", [1, 2], "top level: must be a mapping of keys to values, got a list of 2"),
    ("boolean mass", _with(("mass_kg",), True), "mass_kg: must be a number, got a boolean (True)"),
]


@pytest.mark.parametrize(("case", "doc", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_parameter_file_gives_one_clear_message(tmp_path, case, doc, message):
    path = _write(tmp_path, doc)
    with pytest.raises(ConfigError) as info:
        load_heli_params(path)
    assert str(info.value) == f"{path}: {message}"


def test_unparsable_yaml_names_file_and_line(tmp_path):
    path = _write(tmp_path, "mass_kg: [1.4\ninertia_kgm2: {")
    with pytest.raises(ConfigError, match=rf"^{path}: not valid YAML \(line \d+, column \d+\)"):
        load_heli_params(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_heli_params(tmp_path / "nope.yaml")


def test_perturbed_scales_mass_and_inertia(params):
    p = params.perturbed(1.2, 1.2)
    assert p.mass_kg == pytest.approx(1.2 * params.mass_kg)
    assert p.inertia[0, 0] == pytest.approx(1.2 * params.inertia[0, 0])
