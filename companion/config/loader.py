"""Reading YAML configuration files into validated frozen dataclasses.

Every error a user can cause with a file ends in one ``ConfigError`` whose
message names the file and the dotted key: ``configs/x.yaml: limits.main_thrust_n:
limits inverted: ...``. The ``Section`` helper is shared by the parameter,
scenario and formation loaders so they all speak the same way.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from companion.core.params import ActuatorLimits, HeliParams, ParamError


def _config_dir() -> Path:
    """configs/ of a source checkout, else the copy a wheel installs under
    ``<prefix>/share/heliform/configs``; ``HELIFORM_CONFIG_DIR`` overrides."""
    env = os.environ.get("HELIFORM_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[2] / "configs"
    if here.is_dir():
        return here
    return Path(sys.prefix) / "share" / "heliform" / "configs"


CONFIG_DIR = _config_dir()


class ConfigError(ValueError):
    """A configuration file is unreadable or wrong; the message says where."""


def load_yaml(path: str | Path) -> Any:
    """The parsed document, or a ConfigError naming the file (and line)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{p}: not valid YAML{where}: {problem}") from None


class Section:
    """A mapping being read, that knows its file and its dotted path.

    Read each key with a typed getter, then call ``done()``: any key left
    unread is unknown and an error (a typo must not be silently ignored).
    """

    def __init__(self, data: Any, file: str | Path, path: str = "") -> None:
        self.file = str(file)
        self.path = path
        if not isinstance(data, dict):
            raise self.error(f"must be a mapping of keys to values, got {_kind(data)}")
        self.data = data
        self._read: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, message: str, name: str | None = None) -> ConfigError:
        where = self.key(name) if name is not None else (self.path or "top level")
        return ConfigError(f"{self.file}: {where}: {message}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., *, required: bool = True) -> Any:
        self._read.add(name)
        if name not in self.data:
            if default is not ...:
                return default
            raise self.error("missing required key", name)
        return self.data[name]

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        minimum: float | None = None,
        above: float | None = None,
        maximum: float | None = None,
    ) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(f"must be a number, got {_kind(v)}", name)
        f = finite_float(v)
        if f is None:
            raise self.error(f"must be finite, got {v if isinstance(v, float) else _kind(v)}", name)
        v = f
        if minimum is not None and v < minimum:
            raise self.error(f"must be >= {minimum:g}, got {v:g}", name)
        if above is not None and v <= above:
            raise self.error(f"must be > {above:g}, got {v:g}", name)
        if maximum is not None and v > maximum:
            raise self.error(f"must be <= {maximum:g}, got {v:g}", name)
        return v

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None, maximum: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(f"must be an integer, got {_kind(v)}", name)
        if minimum is not None and v < minimum:
            raise self.error(f"must be >= {minimum}, got {v}", name)
        if maximum is not None and v > maximum:
            raise self.error(f"must be <= {maximum}, got {v}", name)
        return v

    def boolean(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.error(f"must be true or false, got {_kind(v)}", name)
        return v

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise self.error(f"must be a string, got {_kind(v)}", name)
        if choices is not None and v not in choices:
            raise self.error(f"must be one of {', '.join(choices)}; got {v!r}", name)
        return v

    def numbers(self, name: str, length: int, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(name, default)
        if not isinstance(v, list | tuple) or len(v) != length:
            raise self.error(f"must be a list of {length} numbers, got {_kind(v)}", name)
        out = []
        for i, item in enumerate(v):
            f = None if isinstance(item, bool) or not isinstance(item, int | float) else finite_float(item)
            if f is None:
                raise self.error(f"item {i} must be a finite number, got {_kind(item)}", name)
            out.append(f)
        return tuple(out)

    def section(self, name: str, default: Any = ...) -> Section:
        return Section(self.raw(name, default), self.file, self.key(name))

    def sections(self, name: str) -> Iterator[tuple[str, Section]]:
        """Items of a mapping of mappings, each as a Section."""
        parent = self.section(name)
        for k in list(parent.data):
            yield str(k), parent.section(k)
        parent.done()

    def done(self) -> None:
        unknown = sorted(str(k) for k in self.data if k not in self._read)
        if unknown:
            known = sorted(self._read)
            raise self.error(f"unknown key (known keys here: {', '.join(known)})", unknown[0])


def finite_float(v: int | float) -> float | None:
    """``v`` as a finite float, or None: nan, inf, or an integer too large
    for a float (YAML reads ``1e400`` as inf but ``1000...0`` as an int)."""
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _kind(v: Any) -> str:
    if v is None:
        return "nothing (null)"
    if isinstance(v, bool):
        return f"a boolean ({v})"
    if isinstance(v, str):
        return f"a string ({v!r})"
    if isinstance(v, int) and finite_float(v) is None:
        return f"an integer of {v.bit_length()} bits"
    if isinstance(v, list | tuple):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "a mapping"
    return f"{type(v).__name__} ({v!r})"


def _bounds(s: Section, name: str) -> tuple[float, float]:
    lo, hi = s.numbers(name, 2)
    return lo, hi


def parse_heli_params(data: Any, file: str | Path) -> HeliParams:
    """HeliParams from a parsed document (see configs/ikarus_eco.yaml)."""
    top = Section(data, file)
    top.string("schema", choices=("heliform/heli-params/1",))
    name = top.string("name")
    mass = top.number("mass_kg")
    gravity = top.number("gravity_mps2", 9.81)
    ii = top.section("inertia_kgm2")
    xx, yy, zz = ii.number("xx"), ii.number("yy"), ii.number("zz")
    xy, xz, yz = ii.number("xy", 0.0), ii.number("xz", 0.0), ii.number("yz", 0.0)
    ii.done()
    # Entries of the tensor as they stand in the matrix (products of inertia
    # with their sign), body FRD axes about the centre of gravity.
    inertia = ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))
    l_r = top.number("main_rotor_offset_m")
    l_t = top.number("tail_arm_m")
    k_m = top.number("torque_coeff_m")
    dr = top.section("drag_nspm")
    drag = (dr.number("x"), dr.number("y"), dr.number("z"))
    dr.done()
    cp = top.section("control_point_m")
    point = (cp.number("x"), cp.number("y"), cp.number("z"))
    cp.done()
    lim = top.section("limits")
    limits_args = {n: _bounds(lim, n) for n in ("roll_moment_nm", "pitch_moment_nm", "main_thrust_n", "tail_thrust_n")}
    lim.done()
    top.done()
    try:
        limits = ActuatorLimits(**limits_args)
        return HeliParams(
            mass_kg=mass,
            inertia_kgm2=inertia,
            main_rotor_offset_m=l_r,
            tail_arm_m=l_t,
            torque_coeff_m=k_m,
            drag_nspm=drag,
            control_point_m=point,
            limits=limits,
            gravity_mps2=gravity,
            name=name,
        )
    except ParamError as exc:
        raise ConfigError(f"{file}: {exc.key}: {exc.message}") from None


def load_heli_params(path: str | Path | None = None) -> HeliParams:
    """Load and validate a helicopter parameter file (default: the Ikarus ECO)."""
    path = CONFIG_DIR / "ikarus_eco.yaml" if path is None else Path(path)
    return parse_heli_params(load_yaml(path), path)
