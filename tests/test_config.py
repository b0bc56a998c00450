"""Tests of the validated configuration loader and the service configuration schema."""

from __future__ import annotations

import dataclasses
import math
import pickle
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import (
    DEFAULT_CONFIG_PATH,
    DEFAULT_RIG_PATH,
    AutopilotConfig,
    ServiceConfig,
    config_reference,
    load_service_config,
)
from companion.errors import ConfigError, PipetrackError, RigError
from companion.settings import (
    describe,
    leaf_keys,
    load_file,
    load_section,
    load_toml,
    markdown_row,
    setting,
)

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs" / "config.md"
PACKAGE = REPO / "companion"

FUZZ = settings(
    max_examples=150,
    derandomize=True,
    database=None,  # derandomized: nothing worth storing, and no .hypothesis/ left behind
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def write(tmp_path: Path, text: str, name: str = "pipetrack.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def assert_one_line(err: ConfigError, path: Path | None, key: str | None) -> str:
    """The CLI prints str(err) after 'pipetrack: error: ': it must be one line."""
    text = str(err)
    assert len(text.splitlines()) == 1, text
    assert "\n" not in text and "\r" not in text
    expected_prefix = ": ".join(str(p) for p in (path, key) if p is not None)
    assert text.startswith(expected_prefix + ": "), text
    assert err.key == key
    assert err.path == (None if path is None else str(path))
    return text


# ----------------------------------------------------------------- defaults


def test_defaults_without_a_file_match_the_brief() -> None:
    cfg = load_service_config(None)
    assert cfg == ServiceConfig()
    # Independent truth: the values the design brief fixes.
    assert cfg.vehicle.id == "rov1"
    assert cfg.rig.path == ""
    assert cfg.rig_path == PACKAGE / "data" / "rigs" / "default" / "rig.toml"
    assert cfg.rig_path == DEFAULT_RIG_PATH
    assert cfg.pipe.diameter_m is None
    assert cfg.autopilot == AutopilotConfig(
        url="tcp:127.0.0.1:5777",
        gcs_sysid=255,
        own_sysid=1,
        own_compid=191,
        control_path="guided",
        setpoint_rate_hz=10.0,
        heartbeat_rate_hz=1.0,
    )
    e = cfg.echosounder
    assert (e.url, e.baud, e.format, e.no_echo, e.max_range_m) == ("", 9600, "auto", "zero", 50.0)
    c = cfg.cameras
    assert (c.left_url, c.right_url, c.time_offset_s, c.rate_hz) == ("", "", 0.0, 10.0)
    assert (cfg.perception.detector, cfg.perception.min_confidence) == ("pipetrack", 0.4)
    assert (cfg.localization.method, cfg.localization.min_plane_angle_deg) == ("auto", 2.0)
    t = cfg.tracking
    assert (t.gate_sigma, t.lost_after_s, t.process_noise_pos_m, t.process_noise_angle_deg) == (
        3.5,
        3.0,
        0.02,
        0.5,
    )
    g = cfg.guidance
    assert (g.rate_hz, g.horizon, g.standoff_m, g.speed_mps) == (10.0, 20, 1.5, 0.3)
    assert (g.min_clearance_m, g.solver, g.max_iter) == (0.5, "gn-qp", 3)
    assert (cfg.telemetry.zenoh_config, cfg.telemetry.rate_hz) == ("", 2.0)
    assert cfg.zenoh_config_path is None
    assert cfg.log.dir == "missions"


def test_config_is_frozen() -> None:
    cfg = ServiceConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.autopilot.gcs_sysid = 1  # type: ignore[misc]


def test_empty_file_gives_the_defaults(tmp_path: Path) -> None:
    assert load_service_config(write(tmp_path, "")) == ServiceConfig()


def test_defaults_ignore_home_and_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A poisoned home directory and environment must change nothing.
    home = tmp_path / "home"
    (home / ".config" / "pipetrack").mkdir(parents=True)
    for p in (home / "pipetrack.toml", home / ".config" / "pipetrack" / "pipetrack.toml"):
        p.write_text("[vehicle]\nid = 'poison'\n", encoding="utf-8")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home / ".config"))
    monkeypatch.setenv("PIPETRACK_CONFIG", str(home / "pipetrack.toml"))
    monkeypatch.setenv("PIPETRACK_VEHICLE_ID", "poison")
    monkeypatch.chdir(home)
    assert load_service_config(None) == ServiceConfig()
    assert load_service_config(write(tmp_path, "")) == ServiceConfig()


# ----------------------------------------------------------- shipped config


def test_shipped_config_equals_the_defaults() -> None:
    assert DEFAULT_CONFIG_PATH == PACKAGE / "data" / "pipetrack.toml"
    assert load_service_config(DEFAULT_CONFIG_PATH) == ServiceConfig()


def test_shipped_config_mentions_every_key() -> None:
    text = DEFAULT_CONFIG_PATH.read_text(encoding="utf-8")
    present = set(leaf_keys(tomllib.loads(text)))
    for doc in describe(ServiceConfig):
        if doc.default == "unset":
            # TOML has no null: an unset key is shown commented out in its table.
            table, name = doc.key.rsplit(".", 1)
            section = text.split(f"[{table}]", 1)[1].split("\n[", 1)[0]
            assert re.search(rf"^# {name} = ", section, re.M), doc.key
            assert doc.key not in present
        else:
            assert doc.key in present, doc.key


def test_shipped_config_comments_every_key() -> None:
    lines = DEFAULT_CONFIG_PATH.read_text(encoding="utf-8").splitlines()
    assignment = re.compile(r"^[A-Za-z0-9_]+ = ")
    for i, line in enumerate(lines):
        if not assignment.match(line):
            continue
        j = i - 1
        while j >= 0 and assignment.match(lines[j]):  # keys may share one comment
            j -= 1
        assert j >= 0 and lines[j].startswith("#"), f"line {i + 1} has no comment: {line}"


# --------------------------------------------------------------------- docs


def test_docs_list_every_key_in_sync_with_the_schema() -> None:
    text = DOCS.read_text(encoding="utf-8")
    docs = describe(ServiceConfig)
    assert len(docs) == len({d.key for d in docs}) > 30
    for d in docs:
        assert f"`{d.key}`" in text, d.key
        # The whole row (type, default, range, meaning) must match the schema.
        assert markdown_row(d) in text, (
            f"docs/config.md is out of date for {d.key}; regenerate its tables with"
            " companion.config.config_reference()"
        )
    assert config_reference() in text


def test_describe_reports_types_defaults_and_ranges() -> None:
    by_key = {d.key: d for d in describe(ServiceConfig)}
    assert by_key["autopilot.gcs_sysid"].type == "integer"
    assert by_key["autopilot.gcs_sysid"].range == "1 .. 255"
    assert by_key["autopilot.gcs_sysid"].default == "255"
    assert by_key["autopilot.url"].default == '"tcp:127.0.0.1:5777"'
    assert by_key["autopilot.control_path"].range == 'one of "guided", "alt_hold"'
    assert by_key["pipe.diameter_m"].default == "unset"
    assert by_key["pipe.diameter_m"].type == "float"
    assert by_key["localization.min_plane_angle_deg"].range.startswith("> 0.0")
    assert "115200" in by_key["echosounder.baud"].range
    assert all(d.doc for d in by_key.values())
    assert "rig_path" not in " ".join(by_key)  # derived, not a key


# ---------------------------------------------------- service config errors

# (TOML text, dotted key, fragment of the reason)
SERVICE_ERRORS = [
    ("bogus = 1\n", "bogus", "unknown key (known: vehicle, rig, pipe, autopilot"),
    ("[bogus]\nx = 1\n", "bogus", "unknown key"),
    ("[autopilot]\nbogus = 1\n", "autopilot.bogus", "unknown key (known: url, gcs_sysid"),
    ("[autopilot.sub]\nx = 1\n", "autopilot.sub", "unknown key"),
    ('[autopilot]\n"two words" = 1\n', 'autopilot."two words"', "unknown key"),
    ('[autopilot]\n"a\\nb" = 1\n', 'autopilot."a\\nb"', "unknown key"),
    ("autopilot = 3\n", "autopilot", "expected table, found integer 3"),
    ('[autopilot]\ngcs_sysid = "255"\n', "autopilot.gcs_sysid", "expected integer, found string"),
    ("[autopilot]\ngcs_sysid = 2.0\n", "autopilot.gcs_sysid", "expected integer, found float"),
    ("[autopilot]\ngcs_sysid = true\n", "autopilot.gcs_sysid", "expected integer, found boolean"),
    ("[guidance]\nrate_hz = true\n", "guidance.rate_hz", "expected float, found boolean"),
    ("[guidance]\nrate_hz = [10.0]\n", "guidance.rate_hz", "expected float, found array"),
    ("[vehicle]\nid = 7\n", "vehicle.id", "expected string, found integer"),
    ("[log]\ndir = 1979-05-27\n", "log.dir", "expected string, found date"),
    ("[autopilot]\ngcs_sysid = 0\n", "autopilot.gcs_sysid", "out of range: 0 (allowed: 1 .. 255)"),
    ("[autopilot]\ngcs_sysid = 256\n", "autopilot.gcs_sysid", "out of range: 256"),
    ("[autopilot]\nsetpoint_rate_hz = 5\n", "autopilot.setpoint_rate_hz", "out of range: 5.0"),
    ("[guidance]\nrate_hz = 0.5\n", "guidance.rate_hz", "allowed: 1.0 .. 50.0"),
    ("[guidance]\nhorizon = 4\n", "guidance.horizon", "out of range"),
    ("[guidance]\nspeed_mps = -0.1\n", "guidance.speed_mps", "out of range"),
    (
        "[localization]\nmin_plane_angle_deg = 0.0\n",
        "localization.min_plane_angle_deg",
        "out of range: 0.0 (allowed: > 0.0",
    ),
    ("[pipe]\ndiameter_m = 0\n", "pipe.diameter_m", "out of range"),
    ("[perception]\nmin_confidence = 1.01\n", "perception.min_confidence", "out of range"),
    ("[guidance]\nrate_hz = nan\n", "guidance.rate_hz", "must be a finite number, found nan"),
    ("[tracking]\nlost_after_s = inf\n", "tracking.lost_after_s", "finite"),
    ("[guidance]\nrate_hz = " + "9" * 400 + "\n", "guidance.rate_hz", "does not fit a float"),
    (
        '[autopilot]\ncontrol_path = "manual"\n',
        "autopilot.control_path",
        'must be one of "guided", "alt_hold", found string "manual"',
    ),
    ("[autopilot]\ncontrol_path = 1\n", "autopilot.control_path", "must be one of"),
    ('[echosounder]\nformat = "3p2"\n', "echosounder.format", "must be one of"),
    ('[guidance]\nsolver = "IPOPT"\n', "guidance.solver", "must be one of"),
    ("[echosounder]\nbaud = 9601\n", "echosounder.baud", "must be one of 1200, 2400"),
    ('[vehicle]\nid = "rov 1"\n', "vehicle.id", "must match [A-Za-z0-9_-]+"),
    ('[vehicle]\nid = "rov/1"\n', "vehicle.id", "must match"),
    ('[vehicle]\nid = ""\n', "vehicle.id", "must match"),
    ('[autopilot]\nurl = ""\n', "autopilot.url", "must not be empty"),
    ('[log]\ndir = ""\n', "log.dir", "must not be empty"),
]


@pytest.mark.parametrize(("text", "key", "reason"), SERVICE_ERRORS)
def test_service_config_errors_name_file_and_key(
    tmp_path: Path, text: str, key: str, reason: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    line = assert_one_line(info.value, path, key)
    assert reason in info.value.reason
    assert line == f"{path}: {key}: {info.value.reason}"


def test_unknown_key_lists_the_known_keys(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_service_config(write(tmp_path, "[guidance]\nrate = 10\n"))
    assert info.value.reason == (
        "unknown key (known: rate_hz, horizon, standoff_m, speed_mps, min_clearance_m,"
        " min_seafloor_clearance_m, min_forward_clearance_m, u_max_mps, v_max_mps, w_max_mps,"
        " r_max_degps, cross_track_weight, standoff_weight, heading_weight, speed_weight,"
        " input_weight, input_rate_weight, input_moves, solver, max_iter, max_solve_ms,"
        " disturbance_gain, compile, cache_dir)"
    )


@pytest.mark.parametrize(
    ("text", "attr", "expected"),
    [
        ("[guidance]\nrate_hz = 20\n", ("guidance", "rate_hz"), 20.0),  # int for a float
        ("[autopilot]\ngcs_sysid = 1\n", ("autopilot", "gcs_sysid"), 1),  # inclusive bounds
        ("[autopilot]\ngcs_sysid = 255\n", ("autopilot", "gcs_sysid"), 255),
        ("[autopilot]\nsetpoint_rate_hz = 10\n", ("autopilot", "setpoint_rate_hz"), 10.0),
        ('[autopilot]\ncontrol_path = "alt_hold"\n', ("autopilot", "control_path"), "alt_hold"),
        ("[echosounder]\nbaud = 115200\n", ("echosounder", "baud"), 115200),
        ('[echosounder]\nformat = "2P3"\n', ("echosounder", "format"), "2P3"),
        ("[pipe]\ndiameter_m = 0.14\n", ("pipe", "diameter_m"), 0.14),
        ('[vehicle]\nid = "Rov_2-b"\n', ("vehicle", "id"), "Rov_2-b"),
        ('[localization]\nmethod = "mono-echo"\n', ("localization", "method"), "mono-echo"),
        ("[cameras]\ntime_offset_s = -0.25\n", ("cameras", "time_offset_s"), -0.25),
    ],
)
def test_valid_values_load(
    tmp_path: Path, text: str, attr: tuple[str, str], expected: object
) -> None:
    cfg = load_service_config(write(tmp_path, text))
    value = getattr(getattr(cfg, attr[0]), attr[1])
    assert value == expected
    assert type(value) is type(expected)
    # Everything else keeps its default.
    section = attr[0]
    assert dataclasses.replace(cfg, **{section: getattr(ServiceConfig(), section)}) == (
        ServiceConfig()
    )


# --------------------------------------------------------------- file errors


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    assert assert_one_line(info.value, path, None) == f"{path}: file not found"


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_service_config(tmp_path)
    assert_one_line(info.value, tmp_path, None)


@pytest.mark.parametrize(
    ("text", "line", "column"),
    [
        ("[autopilot]\nurl = tcp:1\n", 2, 7),
        ("a = 1\n  b = = 2\n", 2, 7),
    ],
)
def test_toml_syntax_error_gives_line_and_column(
    tmp_path: Path, text: str, line: int, column: int
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    msg = assert_one_line(info.value, path, None)
    assert f"TOML syntax error at line {line}, column {column}: " in msg
    assert (info.value.line, info.value.column) == (line, column)


@pytest.mark.parametrize(
    "text",
    [
        "a = ",  # error at end of document
        "[vehicle]\nid = 'a'\nid = 'b'",  # duplicate key
        "x = " + "[" * 3000,  # tomllib recurses: RecursionError
        "x = " + "1" * 5000,  # int literal longer than Python converts: ValueError
    ],
    ids=["at-end", "duplicate", "deep-nesting", "huge-int"],
)
def test_other_toml_errors_are_config_errors(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    assert_one_line(info.value, path, None)


def test_invalid_utf8_gives_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_bytes(b"[vehicle]\nid = '\xff'\n")
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    assert "not valid UTF-8 at line 2, byte 7" in assert_one_line(info.value, path, None)


def test_byte_order_mark_is_tolerated(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[vehicle]\nid = 'bom'\n")
    assert load_service_config(path).vehicle.id == "bom"


# ------------------------------------------------------------ path resolution


def test_relative_rig_path_is_relative_to_the_config_file(tmp_path: Path) -> None:
    sub = tmp_path / "etc"
    sub.mkdir()
    path = write(sub, '[rig]\npath = "rigs/left_only/rig.toml"\n')
    cfg = load_service_config(path)
    assert cfg.rig.path == "rigs/left_only/rig.toml"
    assert cfg.rig_path == sub / "rigs" / "left_only" / "rig.toml"  # existence not checked


def test_relative_config_path_gives_absolute_rig_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "conf").mkdir()
    write(tmp_path / "conf", '[rig]\npath = "../rig.toml"\n[telemetry]\nzenoh_config = "z.json5"\n')
    monkeypatch.chdir(tmp_path)
    cfg = load_service_config(Path("conf") / "pipetrack.toml")
    assert cfg.rig_path == tmp_path / "rig.toml"
    assert cfg.zenoh_config_path == tmp_path / "conf" / "z.json5"
    assert cfg.rig_path.is_absolute()


def test_absolute_rig_path_is_kept(tmp_path: Path) -> None:
    rig = tmp_path / "elsewhere" / "rig.toml"
    cfg = load_service_config(write(tmp_path, f"[rig]\npath = {str(rig)!r}\n"))
    assert cfg.rig_path == rig


def test_log_dir_stays_a_string(tmp_path: Path) -> None:
    cfg = load_service_config(write(tmp_path / "", '[log]\ndir = "runs/today"\n'))
    assert cfg.log.dir == "runs/today"


# ------------------------------------------------------ the generic loader


@dataclass(frozen=True, slots=True)
class Mount:
    calibration: str = field(metadata={"doc": "required key"})
    position_m: tuple[float, float, float] = setting((0.0, 0.0, 0.0), doc="position")
    gains: tuple[float, ...] = field(default=(1.0,), metadata={"min_exclusive": 0.0, "doc": "g"})
    mode: Literal["a", "b"] | None = setting(None, doc="optional enum")
    name: str | None = setting(None, doc="optional string")


@dataclass(frozen=True, slots=True)
class Window:
    lo: float = field(default=0.0, metadata={"min": 0.0, "doc": "lower"})
    hi: float = field(default=1.0, metadata={"max": 10.0, "doc": "upper"})

    def __post_init__(self) -> None:
        if self.lo >= self.hi:
            raise ValueError(f"lo ({self.lo}) must be below hi ({self.hi})")


@dataclass(frozen=True, slots=True)
class Rig:
    left: Mount | None = None
    window: Window = field(default_factory=lambda: Window(lo=2.0, hi=5.0))
    enabled: bool = setting(True, doc="flag")


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("[left]\nposition_m = [0.0, 0.0]\n", "left.calibration", "missing required key"),
        (
            "[left]\ncalibration = 'l.yaml'\nposition_m = [0.0, 0.0]\n",
            "left.position_m",
            "expected an array of 3 elements, found 2",
        ),
        (
            "[left]\ncalibration = 'l.yaml'\nposition_m = [0.0, 'x', 0.0]\n",
            "left.position_m[1]",
            'expected float, found string "x"',
        ),
        (
            "[left]\ncalibration = 'l.yaml'\nposition_m = 1.0\n",
            "left.position_m",
            "expected array of 3 floats, found float",
        ),
        (
            "[left]\ncalibration = 'l.yaml'\ngains = [1.0, 0.0]\n",
            "left.gains[1]",
            "out of range: 0.0 (allowed: > 0.0)",
        ),
        ("[left]\ncalibration = 'l.yaml'\nmode = 'c'\n", "left.mode", "must be one of"),
        ("[left]\ncalibration = 'l.yaml'\nname = 3\n", "left.name", "expected string"),
        ("left = 'x'\n", "left", "expected table, found string"),
        ("[window]\nlo = 6.0\n", "window", "lo (6.0) must be below hi (5.0)"),
        ("[window]\nlo = -1\n", "window.lo", "out of range"),
        ("enabled = 1\n", "enabled", "expected boolean, found integer"),
    ],
)
def test_generic_loader_errors(tmp_path: Path, text: str, key: str, reason: str) -> None:
    path = write(tmp_path, text, "rig.toml")
    with pytest.raises(RigError) as info:
        load_file(Rig, path, error_cls=RigError)
    assert reason in info.value.reason
    assert_one_line(info.value, path, key)


def test_generic_loader_values(tmp_path: Path) -> None:
    text = (
        "enabled = false\n[left]\ncalibration = 'l.yaml'\nposition_m = [1, 2.5, -3]\n"
        "gains = [0.5, 2]\nmode = 'b'\n[window]\nhi = 9\n"
    )
    rig = load_file(Rig, write(tmp_path, text, "rig.toml"))
    assert rig.left == Mount(
        calibration="l.yaml", position_m=(1.0, 2.5, -3.0), gains=(0.5, 2.0), mode="b"
    )
    assert all(type(v) is float for v in rig.left.position_m + rig.left.gains)
    # An absent key of a present sub-table keeps the parent's default (lo = 2.0).
    assert rig.window == Window(lo=2.0, hi=9.0)
    assert rig.enabled is False
    assert load_file(Rig, write(tmp_path, "", "empty.toml")) == Rig()


def test_generic_describe() -> None:
    by_key = {d.key: d for d in describe(Rig)}
    assert list(by_key) == [
        "left.calibration",
        "left.position_m",
        "left.gains",
        "left.mode",
        "left.name",
        "window.lo",
        "window.hi",
        "enabled",
    ]
    assert by_key["left.calibration"].default == "required"
    assert by_key["left.position_m"].type == "array of 3 floats"
    assert by_key["left.position_m"].default == "[0.0, 0.0, 0.0]"
    assert by_key["left.gains"].type == "array of floats"
    assert by_key["left.gains"].range == "each > 0.0"
    assert by_key["left.mode"].range == 'one of "a", "b"'
    assert by_key["window.lo"].default == "2.0"  # the parent's default, not the class's
    assert by_key["enabled"].default == "true"


def test_load_section_with_prefix_and_no_path() -> None:
    with pytest.raises(ConfigError) as info:
        load_section(Window, {"mid": 1.0}, path=None, prefix="cfg.window")
    assert str(info.value) == "cfg.window.mid: unknown key (known: lo, hi)"
    with pytest.raises(ConfigError) as info:
        load_section(Window, [1.0], path=None)  # type: ignore[arg-type]
    assert str(info.value) == "expected table, found array"


def test_load_toml_returns_the_document(tmp_path: Path) -> None:
    assert load_toml(write(tmp_path, "[a]\nb = [1, 2]\n")) == {"a": {"b": [1, 2]}}
    with pytest.raises(RigError):
        load_toml(tmp_path / "missing.toml", error_cls=RigError)


def test_schema_errors_are_programming_errors() -> None:
    @dataclass(frozen=True)
    class Bad:
        x: dict[str, int] = field(default_factory=dict)

    @dataclass(frozen=True)
    class Typo:
        x: int = field(default=1, metadata={"mni": 0})

    with pytest.raises(TypeError):
        load_section(Bad, {"x": {}}, path=None)
    with pytest.raises(TypeError):
        load_section(Typo, {}, path=None)
    with pytest.raises(TypeError):
        load_section(int, {}, path=None)


# ---------------------------------------------------------------- errors


def test_config_error_rendering() -> None:
    assert str(ConfigError("a.toml", "x.y", "bad")) == "a.toml: x.y: bad"
    assert str(ConfigError("a.toml", None, "bad")) == "a.toml: bad"
    assert str(ConfigError(None, "x.y", "bad")) == "x.y: bad"
    assert str(ConfigError(None, None, "bad")) == "bad"
    two_lines = ConfigError(Path("d/a.toml"), "k", "two\nlines\r\nhere")
    assert str(two_lines) == "d/a.toml: k: two lines here"
    assert str(ConfigError("a\u2028b.toml", "k\x1b[2J", "r\x85s")) == "a b.toml: k [2J: r s"
    err = RigError("r.toml", "cameras.left", "bad")
    assert isinstance(err, ConfigError) and isinstance(err, PipetrackError)
    again = pickle.loads(pickle.dumps(err))
    assert type(again) is RigError and str(again) == str(err)


# ----------------------------------------------------------------- fuzzing

SCHEMA_KEYS = [d.key for d in describe(ServiceConfig)]

scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 1, 5, 10, 20, 100, 255, 256, 9600, 115200]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-2.0, max_value=60.0),
    st.text(max_size=12),
    st.sampled_from(["guided", "alt_hold", "auto", "3P2", "nmea", "zero", "max", "ipopt", "rov1"]),
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=6,
)


PLAUSIBLE = {
    "float": st.floats(min_value=-1.0, max_value=130.0) | st.integers(min_value=-1, max_value=130),
    "integer": st.integers(min_value=-1, max_value=300) | st.sampled_from([9600, 115200, 9601]),
    "string": st.sampled_from(
        [
            "",
            "rov1",
            "rov 1",
            "guided",
            "alt_hold",
            "auto",
            "3P2",
            "mm",
            "nmea",
            "zero",
            "max",
            "pipetrack",
            "stereo",
            "mono-echo",
            "sqpmethod",
            "ipopt",
            "tcp:127.0.0.1:5760",
        ]
    ),
}
TYPE_OF = {d.key: d.type for d in describe(ServiceConfig)}


@st.composite
def service_tables(draw: st.DrawFn) -> dict[str, Any]:
    """Tables shaped like the schema: real keys (rarely a stray one), mostly plausible values."""
    keys = draw(st.lists(st.sampled_from(SCHEMA_KEYS), max_size=6))
    if draw(st.integers(0, 9)) == 0:
        keys.append(draw(st.text(max_size=8)))
    table: dict[str, Any] = {}
    for key in keys:
        *parents, leaf = key.split(".")
        node: Any = table
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                break
        else:
            plausible = PLAUSIBLE.get(TYPE_OF.get(key, ""))
            if plausible is not None and draw(st.integers(0, 9)) > 0:
                node[leaf] = draw(plausible)
            else:
                node[leaf] = draw(values)
    return table


def _lookup(cfg: object, key: str) -> object:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


@FUZZ
@given(table=service_tables())
def test_fuzz_schema_shaped_tables(table: dict[str, Any]) -> None:
    try:
        cfg = load_section(ServiceConfig, table, path="fuzz.toml")
    except ConfigError as err:
        text = str(err)
        assert len(text.splitlines()) == 1 and text.startswith("fuzz.toml: ")
        return
    # Accepted: every given value is what the config holds (ints widened to floats).
    for key in leaf_keys(table):
        assert key in SCHEMA_KEYS
        value: Any = table
        for part in key.split("."):
            value = value[part]
        held = _lookup(cfg, key)
        if isinstance(value, list):
            value = tuple(value)
        assert held == value
        if isinstance(held, float):
            assert math.isfinite(held)


@FUZZ
@given(text=st.text(max_size=200))
def test_fuzz_arbitrary_text_only_raises_config_error(
    tmp_path_factory: pytest.TempPathFactory, text: str
) -> None:
    path = tmp_path_factory.getbasetemp() / "fuzz_text.toml"
    path.write_text(text, encoding="utf-8")
    try:
        load_service_config(path)
    except ConfigError as err:
        assert len(str(err).splitlines()) == 1
        assert str(err).startswith(f"{path}: ")


@FUZZ
@given(
    data=st.binary(max_size=120)
    | st.lists(
        st.sampled_from(
            [
                b"[autopilot]\n",
                b"[guidance]\n",
                b"url = ",
                b"rate_hz = ",
                b"gcs_sysid = ",
                b"1",
                b"1.5",
                b"true",
                b'"x"',
                b"[",
                b"]",
                b"\n",
                b"\xff",
                b"=",
                b"{",
                b"}",
                b".",
                b"nan",
                b"'",
                b"#",
                b"[[a]]\n",
            ]
        ),
        max_size=30,
    ).map(b"".join)
)
def test_fuzz_arbitrary_bytes_only_raise_config_error(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    path = tmp_path_factory.getbasetemp() / "fuzz_bytes.toml"
    path.write_bytes(data)
    try:
        load_service_config(path)
    except ConfigError as err:
        assert len(str(err).splitlines()) == 1
