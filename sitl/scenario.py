"""Scenario files: TOML descriptions of a simulated mission (README "Scenario files").

Built-in scenarios live beside this module in ``scenarios/NAME.toml``. The schema is the tree
of frozen dataclasses below: each field is a key, its metadata gives the range and a one-line
meaning (the README's table is checked against :func:`describe`). An unknown key, a wrong type
or an out-of-range value raises :class:`ScenarioError`, whose text is one line naming the file
and the dotted key.

(The companion has its own configuration loader; the simulator may not import it, DESIGN.md.)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

BUILTIN_DIR = Path(__file__).resolve().parent / "scenarios"

T = TypeVar("T")


class ScenarioError(ValueError):
    """A scenario file could not be used. ``str()`` is one line: ``path: key: reason``."""

    def __init__(self, path: str, key: str | None, reason: str) -> None:
        self.path, self.key, self.reason = path, key, " ".join(reason.split())
        super().__init__(": ".join(p for p in (path, key, self.reason) if p))


def key(default: Any, doc: str, lo: float | None = None, hi: float | None = None) -> Any:
    """A schema field: default, one-line meaning, and an inclusive numeric range."""
    meta: dict[str, Any] = {"doc": doc}
    if lo is not None:
        meta["lo"] = lo
    if hi is not None:
        meta["hi"] = hi
    if isinstance(default, list | dict):
        raise TypeError("defaults must be immutable")
    return field(default=default, metadata=meta)


Pair = tuple[float, float]


@dataclass(frozen=True, slots=True)
class SeafloorSpec:
    depth_m: float = key(10.0, "seafloor depth at the world origin, m", 0.5, 6000.0)
    slope_deg: Pair = key((0.0, 0.0), "rise toward north, toward east, degrees", -30.0, 30.0)


@dataclass(frozen=True, slots=True)
class WaterSpec:
    current_ne_mps: Pair = key((0.0, 0.0), "constant current, north and east, m/s", -3.0, 3.0)
    current_variation_mps: float = key(
        0.0, "amplitude of the slow variation added to the current, m/s", 0.0, 2.0
    )
    current_period_s: float = key(600.0, "period of that variation, s", 10.0, 1e5)
    turbidity: float = key(0.1, "0 clear .. 1 very turbid", 0.0, 1.0)
    ambient: float = key(
        1.0, "daylight reaching the scene, 0 (night: lamps only) .. 1 (the cameras' reference)",
        0.0, 1.0,
    )


@dataclass(frozen=True, slots=True)
class PipeSpec:
    path_ne_m: tuple[Pair, ...] = key(
        (), "polyline of [north, east] points on the seafloor, m (required, >= 2 points)"
    )
    diameter_m: float = key(0.3, "outer diameter, m", 0.02, 3.0)
    buried: tuple[Pair, ...] = key((), "arc-length intervals [start, end] hidden in sediment, m")
    bend_radius_m: float = key(
        20.0, "radius of the arcs that round the path's corners, m", 0.0, 1000.0
    )
    free_spans: tuple[tuple[float, float, float], ...] = key(
        (), "[start, end, gap] arc-length intervals lifted gap m off the seabed"
    )
    growth: float = key(0.0, "marine growth on the coating, 0 none .. 1 heavy", 0.0, 1.0)


@dataclass(frozen=True, slots=True)
class DebrisSpec:
    position_ne_m: Pair = key((0.0, 0.0), "centre on the seafloor, [north, east], m")
    length_m: float = key(1.0, "length, m", 0.05, 50.0)
    diameter_m: float = key(0.2, "diameter, m", 0.01, 3.0)
    heading_deg: float = key(0.0, "direction of its axis, degrees from north", -360.0, 360.0)


@dataclass(frozen=True, slots=True)
class RiserTable:
    diameter_m: float = key(0.25, "riser outer diameter, m", 0.05, 2.0)
    hangoff_ne_m: Pair = key((0.0, 0.0), "hang-off point, [north, east], m")
    hangoff_depth_m: float = key(2.0, "hang-off depth, m", 0.0, 3000.0)
    touchdown_ne_m: Pair = key((120.0, 0.0), "touchdown point on the seafloor, [north, east], m")
    sag_depth_m: float = key(30.0, "depth of the sag bend, m", 0.0, 3000.0)
    hog_depth_m: float = key(18.0, "depth of the hog bend, m", 0.0, 3000.0)
    buoyancy_section: Pair = key(
        (0.45, 0.65), "arc-length fractions with buoyancy modules", 0.0, 1.0
    )
    module_diameter_m: float = key(0.8, "buoyancy module diameter, m", 0.05, 5.0)
    module_length_m: float = key(1.2, "buoyancy module length, m", 0.05, 10.0)
    module_pitch_m: float = key(3.0, "distance between module starts, m", 0.1, 50.0)
    sway_amplitude_m: float = key(0.5, "amplitude of the slow lateral oscillation, m", 0.0, 20.0)
    sway_period_s: float = key(60.0, "period of that oscillation, s", 1.0, 3600.0)


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    start_ne_m: Pair = key((0.0, 0.0), "start position of the reference point, m", -1e5, 1e5)
    start_depth_m: float = key(5.0, "start depth, m", 0.0, 6000.0)
    start_yaw_deg: float = key(0.0, "start heading, degrees from north", -360.0, 360.0)
    dvl: bool = key(False, "has a DVL, so the autopilot has a position estimate (GUIDED)")
    roll_pitch_amplitude_deg: Pair = key(
        (3.0, 2.0), "amplitude of the wave-induced roll and pitch motion, degrees", 0.0, 30.0
    )
    lamps: float = key(
        2.0, "intensity of the two forward-down lamps, relative to daylight at 1 m (0: off)",
        0.0, 50.0,
    )
    profile: Literal["bluerov2_heavy", "torpedo_auv"] = key(
        "bluerov2_heavy", "vehicle model: a BlueROV2 Heavy, or a 70 kg torpedo AUV (seed 000)"
    )


@dataclass(frozen=True, slots=True)
class SensorsSpec:
    echosounder_format: Literal["3P2", "3P3", "2P3", "mm", "NMEA-DBT", "NMEA-DPT"] = key(
        "3P3", "output format of the down-looking Tritech echo sounder"
    )
    echosounder_rate_hz: float = key(10.0, "ping rate of the echo sounders, Hz", 0.5, 50.0)
    echosounder_no_echo: Literal["zero", "max"] = key("zero", "what it outputs with no echo")
    forward_echosounder: bool = key(True, "fit a forward-looking echo sounder as well")
    imu_rate_hz: float = key(40.0, "VN-100 $VNYMR output rate, Hz", 1.0, 400.0)
    camera_latency_s: float = key(
        0.1, "time from a camera frame's capture to its delivery to the companion, s", 0.0, 1.0
    )


@dataclass(frozen=True, slots=True)
class MissionSpec:
    standoff_m: float = key(1.5, "height of the reference point above the pipe top, m", 0.3, 20.0)
    speed_mps: float = key(0.3, "along-track speed, m/s", 0.0, 2.0)


@dataclass(frozen=True, slots=True)
class ScenarioFile:
    """The top level of a scenario file."""

    name: str = key("", "scenario name (default: the file name)")
    duration_s: float = key(
        300.0, "simulated duration when --duration is not given, s", 0.1, 86400.0
    )
    seed: int = key(0, "seeds every random source", 0, 2**32 - 1)
    rig: str = key("", "rig TOML, relative to this file (default: the shipped rig)")
    seafloor: SeafloorSpec = SeafloorSpec()
    water: WaterSpec = WaterSpec()
    pipes: tuple[PipeSpec, ...] = key((), "pipelines; the first is the one to follow")
    debris: tuple[DebrisSpec, ...] = key((), "debris lying on the seafloor")
    riser: RiserTable | None = key(None, "a lazy wave riser (followed when there is no pipe)")
    vehicle: VehicleSpec = VehicleSpec()
    sensors: SensorsSpec = SensorsSpec()
    mission: MissionSpec = MissionSpec()


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario. ``rig`` is resolved relative to the scenario file."""

    name: str
    duration_s: float
    seed: int
    rig: Path | None
    seafloor: SeafloorSpec
    water: WaterSpec
    pipes: tuple[PipeSpec, ...]
    vehicle: VehicleSpec
    mission: MissionSpec
    debris: tuple[DebrisSpec, ...] = ()
    riser: RiserTable | None = None
    sensors: SensorsSpec = SensorsSpec()
    path: Path | None = None


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve_scenario(name_or_path: str) -> Path:
    """A built-in name (``straight``) or a path to a TOML file.

    :raises ScenarioError: when it is neither.
    """
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists() or "/" in name_or_path:
        return candidate
    builtin = BUILTIN_DIR / f"{name_or_path}.toml"
    if builtin.exists():
        return builtin
    raise ScenarioError(
        name_or_path, None, f"no such scenario (built-in: {', '.join(builtin_names())})"
    )


def load_scenario(name_or_path: str) -> Scenario:
    """Load and validate a scenario by built-in name or path.

    :raises ScenarioError: for a missing file, bad TOML, unknown keys, wrong types or ranges.
    """
    path = resolve_scenario(name_or_path)
    where = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ScenarioError(where, None, "file not found") from err
    except IsADirectoryError as err:
        raise ScenarioError(where, None, "is a directory, not a file") from err
    except OSError as err:
        raise ScenarioError(where, None, f"cannot read: {err.strerror}") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError, ValueError) as err:
        raise ScenarioError(where, None, f"invalid TOML: {err}") from err
    try:
        f = _build(ScenarioFile, doc, "")
    except _InvalidError as err:
        raise ScenarioError(where, err.key, err.reason) from None
    for i, p in enumerate(f.pipes):
        if len(p.path_ne_m) < 2:
            raise ScenarioError(where, f"pipes[{i}].path_ne_m", "needs at least 2 points")
        for a, b in zip(p.path_ne_m[:-1], p.path_ne_m[1:], strict=True):
            if math.dist(a, b) < 1e-6:
                raise ScenarioError(where, f"pipes[{i}].path_ne_m", "repeated point")
    if not f.pipes and f.riser is None:
        raise ScenarioError(where, "pipes", "a scenario needs a pipe ([[pipes]]) or a [riser]")
    floor = f.seafloor
    if (
        f.vehicle.start_depth_m
        >= floor.depth_m
        - math.tan(math.radians(floor.slope_deg[0])) * f.vehicle.start_ne_m[0]
        - math.tan(math.radians(floor.slope_deg[1])) * (f.vehicle.start_ne_m[1])
    ):
        raise ScenarioError(where, "vehicle.start_depth_m", "vehicle starts below the seafloor")
    return Scenario(
        name=f.name or path.stem,
        duration_s=f.duration_s,
        seed=f.seed,
        rig=(path.parent / f.rig) if f.rig else None,
        seafloor=f.seafloor,
        water=f.water,
        pipes=f.pipes,
        vehicle=f.vehicle,
        mission=f.mission,
        debris=f.debris,
        riser=f.riser,
        sensors=f.sensors,
        path=path,
    )


@dataclass(frozen=True, slots=True)
class KeyDoc:
    key: str
    default: str
    doc: str


def describe(cls: type = ScenarioFile, prefix: str = "") -> Iterator[KeyDoc]:
    """Every key of the schema with its default and meaning (for the README and its test)."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        dotted = f"{prefix}{f.name}"
        inner = _dataclass_of(tp)
        if inner is not None:
            yield from describe(
                inner, f"{dotted}." if get_origin(tp) is not tuple else f"[[{dotted}]] "
            )
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        yield KeyDoc(dotted, repr(default), f.metadata.get("doc", ""))


# -- the loader ------------------------------------------------------------------------------


class _InvalidError(Exception):
    def __init__(self, key: str, reason: str) -> None:
        self.key, self.reason = key, reason


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass inside ``X``, ``X | None`` or ``tuple[X, ...]``, if any."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return tp
    args = [a for a in get_args(tp) if a is not type(None) and a is not Ellipsis]
    if len(args) == 1 and isinstance(args[0], type) and dataclasses.is_dataclass(args[0]):
        return args[0]
    return None


def _build(cls: type[T], table: Any, prefix: str) -> T:
    if not isinstance(table, Mapping):
        raise _InvalidError(prefix.rstrip(".") or "(top level)", "must be a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in table:
        if k not in fields:
            raise _InvalidError(f"{prefix}{k}", f"unknown key (known: {', '.join(sorted(fields))})")
    values = {}
    for name, f in fields.items():
        if name in table:
            values[name] = _value(hints[name], table[name], f"{prefix}{name}", f.metadata)
    return cls(**values)


def _value(tp: Any, value: Any, dotted: str, meta: Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        inner = [a for a in get_args(tp) if a is not type(None)][0]
        return _value(inner, value, dotted, meta)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, value, f"{dotted}.")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise _InvalidError(
                dotted, f"must be one of {', '.join(map(str, choices))}, got {value!r}"
            )
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list):
            raise _InvalidError(dotted, f"must be an array, got {_toml_type(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            elem = args[0]
            sub = _dataclass_of(elem)
            if sub is not None:
                return tuple(_build(sub, v, f"{dotted}[{i}].") for i, v in enumerate(value))
            return tuple(_value(elem, v, f"{dotted}[{i}]", meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise _InvalidError(dotted, f"must be an array of {len(args)} values, got {len(value)}")
        return tuple(_value(a, v, dotted, meta) for a, v in zip(args, value, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise _InvalidError(dotted, f"must be true or false, got {_toml_type(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _InvalidError(dotted, f"must be an integer, got {_toml_type(value)}")
        _range(float(value), dotted, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _InvalidError(dotted, f"must be a number, got {_toml_type(value)}")
        if not math.isfinite(float(value)):
            raise _InvalidError(dotted, "must be finite")
        _range(float(value), dotted, meta)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _InvalidError(dotted, f"must be a string, got {_toml_type(value)}")
        return value
    raise TypeError(f"unsupported schema type {tp!r} at {dotted}")


def _range(value: float, dotted: str, meta: Mapping[str, Any]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        low = "-inf" if lo is None else f"{lo:g}"
        high = "inf" if hi is None else f"{hi:g}"
        raise _InvalidError(dotted, f"must be in [{low}, {high}], got {value:g}")


def _toml_type(value: object) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a float",
        str: "a string",
        list: "an array",
        dict: "a table",
    }.get(type(value), type(value).__name__)
