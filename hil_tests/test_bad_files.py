"""Files from outside: machine and scenario YAML, recordings, guidance paths and
bias files are refused (file, line, reason) when they could hang the daemon,
mean something other than they read, land a file outside replay's folder, or
carry a value the guidance must never start from."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import signal
import tempfile
import textwrap
import time
import typing
from pathlib import Path
from typing import Any

import pytest

from drivers.settings import CanopenVcuSettings
from pipeline.cli import main
from pipeline.config.files import check_file
from pipeline.config.loader import ConfigError
from pipeline.config.machine import (
    MIN_AB_LENGTH_M,
    VCU_HEARTBEAT_PERIOD_S,
    GeoPoint,
    LineConfig,
    MachineConfig,
    load_machine,
    to_plain,
)
from pipeline.config.scenario import ScenarioConfig
from pipeline.guidance import fusion
from pipeline.guidance.guides import (
    BiasFileError,
    FusedGuide,
    FusedMemory,
    bias_limit_m,
    load_bias,
    save_bias,
)
from pipeline.guidance.lines import LineError, LocalFrame, build_line
from pipeline.recording.replay import ReplayError, replay, restore_attachments

from .conftest import CONFIG, ROOT

TRACTOR = CONFIG / "machines" / "jd7700-soybean.yaml"
A = GeoPoint(lat_deg=40.1, lon_deg=-88.2)


def write(tmp_path: Path, body: str, name: str = "m.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


def extending(tmp_path: Path, body: str) -> Path:
    return write(tmp_path, f"extends: {TRACTOR}\n" + textwrap.dedent(body))


def problems(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_machine(path)
    return [str(p) for p in info.value.problems]


# --------------------------------------------------------------------- YAML structure


def alias_bomb() -> str:
    """Nine levels of nine aliases: 9**9 (387 million) strings once expanded."""
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        ref = f"*a{i - 1}"
        lines.append(f"a{i}: &a{i} [{','.join([ref] * 9)}]")
    return "\n".join(lines) + "\n"


def test_alias_bomb_is_refused_at_once_with_file_and_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bomb.yaml"
    p.write_text(alias_bomb())
    assert p.stat().st_size < 600

    def hung(signum: int, frame: Any) -> None:
        raise TimeoutError("the alias bomb was expanded")

    old = signal.signal(signal.SIGALRM, hung)  # a regression fails, not hangs the suite
    signal.setitimer(signal.ITIMER_REAL, 3.0)
    try:
        t0 = time.perf_counter()
        (problem,) = check_file(p)
        assert main(["check-config", str(p)]) == 1
        assert time.perf_counter() - t0 < 0.5
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
    assert (problem.file, problem.line) == (str(p), 1)
    assert "anchor &a0 refused" in problem.message
    assert capsys.readouterr().out.startswith(f"{p}:1: YAML anchor &a0 refused")


def test_an_alias_and_a_merge_key_are_refused_where_they_are(tmp_path: Path) -> None:
    # an anchor is refused first; an alias alone (to an undefined anchor) too
    p = extending(tmp_path, """
        service: {<<: *base, rate_hz: 5}
        """)
    (msg,) = problems(p)
    assert msg.startswith(f"{p}:3:") and "alias *base refused" in msg


def test_deep_nesting_is_refused(tmp_path: Path) -> None:
    p = write(tmp_path, "name: " + "[" * 1000 + "]" * 1000 + "\n")
    (msg,) = problems(p)
    assert "nested deeper than" in msg


def test_a_device_or_a_huge_file_is_not_read(tmp_path: Path) -> None:
    if Path("/dev/zero").exists():
        p = write(tmp_path, "extends: /dev/zero\n")
        t0 = time.perf_counter()
        (msg,) = problems(p)
        assert time.perf_counter() - t0 < 0.5
        assert "not a regular file" in msg
    big = tmp_path / "big.yaml"
    big.write_text("# " + "x" * (2 << 20) + "\nname: x\n")
    (msg,) = problems(big)
    assert "larger than" in msg


# --------------------------------------------------------------------- YAML 1.1 quirks


@pytest.mark.parametrize(("value", "reason"), [
    ("010", "leading zero"),
    ("0o10", "octal"),
    ("0b101", "binary"),
    ("1_0", "underscores"),
    ("5:00", "sexagesimal"),
    ("-0x20", "signed hexadecimal"),
])
def test_yaml11_integer_forms_are_refused(tmp_path: Path, value: str, reason: str) -> None:
    p = extending(tmp_path, f"""
        vcu:
          node_id: {value}
        """)
    (msg,) = problems(p)
    assert msg.startswith(f"{p}:4: vcu.node_id: {value}: ") and reason in msg, msg


@pytest.mark.parametrize(("value", "reason"), [
    ("02.8", "leading zero"),
    ("0x3", "hexadecimal is accepted for integer fields only"),
    ("2_8.0", "underscores"),
    ("0:30", "sexagesimal"),
    ("1:30.5", "sexagesimal"),
])
def test_yaml11_float_forms_are_refused(tmp_path: Path, value: str, reason: str) -> None:
    p = extending(tmp_path, f"""
        vehicle:
          wheelbase_m: {value}
        """)
    (msg,) = problems(p)
    assert msg.startswith(f"{p}:4: vehicle.wheelbase_m: {value}: ") and reason in msg, msg


def test_hex_stays_allowed_for_can_ids_and_decimals_read_as_written(tmp_path: Path) -> None:
    p = extending(tmp_path, """
        vcu: {node_id: 0x21}
        vehicle: {wheelbase_m: 3, rear_axle_x_m: -0.5, track_width_m: 1.5e+0}
        """)
    m = load_machine(p)
    assert isinstance(m.vcu, CanopenVcuSettings) and m.vcu.node_id == 33
    assert m.vehicle.wheelbase_m == 3.0 and isinstance(m.vehicle.wheelbase_m, float)
    assert m.vehicle.rear_axle_x_m == -0.5 and m.vehicle.track_width_m == 1.5


@pytest.mark.parametrize("value", ["yes", "no", "on", "off", "y", "n", "True", "FALSE"])
def test_only_true_and_false_are_booleans(tmp_path: Path, value: str) -> None:
    p = extending(tmp_path, f"""
        camera:
          subpixel: {value}
        """)
    (msg,) = problems(p)
    assert msg.startswith(f"{p}:4: camera.subpixel: expected a boolean (true/false)"), msg
    assert "write true or false" in msg


def test_a_literal_of_strings_reads_the_text_not_yaml11(tmp_path: Path) -> None:
    m = load_machine(extending(tmp_path, "camera: {median_filter: off}\n"))
    assert m.camera.median_filter == "off"  # type: ignore[union-attr]


# --------------------------------------------------------------------- cross-field rules


def ab_line(tmp_path: Path, b_east_m: float) -> Path:
    lat, lon = LocalFrame(A.lat_deg, A.lon_deg).to_geodetic(b_east_m, 0.0)
    return extending(tmp_path, f"""
        guidance:
          rtk:
            line:
              kind: ab
              a: {{lat_deg: {A.lat_deg}, lon_deg: {A.lon_deg}}}
              b: {{lat_deg: {lat!r}, lon_deg: {lon!r}}}
        """)


def test_an_ab_line_shorter_than_the_minimum_is_refused(tmp_path: Path) -> None:
    for east in (0.0, MIN_AB_LENGTH_M - 0.5):
        (msg,) = problems(ab_line(tmp_path, east))
        assert "guidance.rtk.line.b:" in msg and f"at least {MIN_AB_LENGTH_M:g} m" in msg
    line = load_machine(ab_line(tmp_path, MIN_AB_LENGTH_M + 0.5)).guidance.rtk.line
    assert line is not None
    # a line built in code (a scenario, a test) is held to the same rule
    with pytest.raises(LineError, match="at least"):
        build_line(LineConfig(kind="ab", a=A, b=A), "tangent")


def test_the_vcu_host_timeout_must_outlast_the_tick(tmp_path: Path) -> None:
    p = extending(tmp_path, """
        service: {rate_hz: 1.0}
        vcu: {host_timeout_ms: 300}
        """)
    (msg,) = problems(p)
    assert msg.startswith(f"{p}:4: vcu.host_timeout_ms: 300 ms is shorter than"), msg
    assert "1000 ms at service.rate_hz 1" in msg


def test_the_vcu_heartbeat_and_status_ages_must_outlast_their_periods(tmp_path: Path) -> None:
    p = extending(tmp_path, """
        vcu: {heartbeat_timeout_s: 0.03, max_age_s: 0.03}
        """)
    msgs = problems(p)
    assert any(m.startswith(f"{p}:3: vcu.heartbeat_timeout_s: 0.03 s is shorter than 2 VCU "
                            "heartbeats") for m in msgs), msgs
    assert any("vcu.max_age_s: 0.03 s is shorter than 2 status periods" in m for m in msgs)


def test_the_vcu_heartbeat_period_is_the_contract_s() -> None:
    from firmware_bridge import contract

    (obj,) = [o for o in contract.objects() if o.index == 0x1017]
    assert obj.var is not None and obj.var.default == round(VCU_HEARTBEAT_PERIOD_S * 1000)


# --------------------------------------------------------------------- keys nothing reads

# keys allowed to be read by nothing (none: a key nothing reads is removed)
UNREAD_PENDING_REMOVAL: set[str] = set()


def schema_classes() -> list[type]:
    seen: list[type] = []

    def walk(tp: Any) -> None:
        if typing.get_origin(tp) is not None:
            for a in typing.get_args(tp):
                walk(a)
        elif dataclasses.is_dataclass(tp) and isinstance(tp, type) and tp not in seen:
            seen.append(tp)
            for name, hint in typing.get_type_hints(tp).items():
                if name in {f.name for f in dataclasses.fields(tp)}:
                    walk(hint)

    walk(MachineConfig)
    walk(ScenarioConfig)
    return seen


def test_every_schema_key_is_read_somewhere() -> None:
    """A cheap static check: each field name of the machine and scenario schemas
    appears as ``.name`` in the code (a key nothing reads misleads whoever sets it)."""
    src = "\n".join(p.read_text() for d in ("pipeline", "drivers", "firmware_bridge")
                    for p in sorted((ROOT / d).rglob("*.py")))
    names = {f.name for cls in schema_classes() for f in dataclasses.fields(cls)}
    assert len(names) > 100
    unread = {n for n in names if not re.search(rf"\.{re.escape(n)}\b", src)}
    assert unread == UNREAD_PENDING_REMOVAL
    for p in CONFIG.rglob("*.yaml"):  # and no shipped file sets one
        assert not any(re.search(rf"^\s*{n}\s*:", p.read_text(), re.M)
                       for n in UNREAD_PENDING_REMOVAL), p


# --------------------------------------------------------------------- guidance path


def test_a_path_file_with_a_nan_or_one_point_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "pass.csv"
    f.write_text("lat_deg,lon_deg\n40.1,-88.2\nnan,-88.2\n40.1001,-88.2\n")
    with pytest.raises(LineError, match=r"row 3.*not a finite"):
        build_line(LineConfig(kind="path", file=f), "tangent")
    f.write_text("lat_deg,lon_deg\n40.1,-88.2\n40.1,-88.2\n40.1,-88.2\n")
    with pytest.raises(LineError, match="two distinct points"):
        build_line(LineConfig(kind="path", file=f), "tangent")


# --------------------------------------------------------------------- replay


def crafted_recording(path: Path, attachments: dict[str, bytes]) -> Path:
    """A minimal recording: our metadata, one tick, the given attachments."""
    from mcap.writer import Writer

    from pipeline.recording.recorder import TICK_TOPIC

    machine = load_machine(CONFIG / "mock.yaml")
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        w.add_metadata("rowpilot", {"format": "1", "machine": json.dumps(to_plain(machine)),
                                    "calibration": "null", "file_index": "0"})
        for name, data in attachments.items():
            w.add_attachment(0, 0, name, "application/octet-stream", data)
        sid = w.register_schema("tick", "jsonschema", b"{}")
        ch = w.register_channel(TICK_TOPIC, "json", sid)
        w.add_message(ch, log_time=1, data=b'{"tick": 0}', publish_time=1)
        w.finish()  # type: ignore[no-untyped-call]
    return path


def test_replay_refuses_an_attachment_it_does_not_know(tmp_path: Path) -> None:
    """An attachment named as a path outside replay's folder (absolute, or ``..``
    up from the temporary folder) refuses the replay and writes nothing."""
    absolute = tmp_path / "abs-target"
    rel = Path(os.path.relpath(tmp_path / "rel-target", tempfile.gettempdir()))
    names = [str(absolute), f"../{rel}", "rtk_line/../../x", "calibration:x.json"]
    for i, name in enumerate(names):
        rec = crafted_recording(tmp_path / f"evil-{i}.mcap", {name: b"owned"})
        with pytest.raises(ReplayError, match="unknown attachment") as info:
            replay([rec])
        assert repr(name) in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"evil-{i}.mcap"
                                                         for i in range(len(names))]


def test_a_malformed_tick_is_a_replay_error_not_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = crafted_recording(tmp_path / "odd.mcap", {})  # its one tick is {"tick": 0}
    with pytest.raises(ReplayError, match="tick message 0 is malformed"):
        replay([rec])
    assert main(["replay", str(rec), "--check"]) == 1
    assert "cannot replay: tick message 0 is malformed" in capsys.readouterr().err


def test_known_attachments_are_restored_inside_replay_s_folder(tmp_path: Path) -> None:
    work = tmp_path / "work"
    work.mkdir()
    files = restore_attachments({"rtk_line:../../../../etc/passwd": b"a", "bias:/x/b.json": b"b"},
                                work)
    assert files == {"rtk_line": work.resolve() / "rtk_line.csv",
                     "bias": work.resolve() / "bias.json"}
    assert sorted(p.name for p in work.iterdir()) == ["bias.json", "rtk_line.csv"]
    with pytest.raises(ReplayError, match="twice"):
        restore_attachments({"bias:a": b"1", "bias:b": b"2"}, work)


# --------------------------------------------------------------------- bias file


def fused_machine(bias_file: Path) -> MachineConfig:
    m = load_machine(TRACTOR)
    lat, lon = LocalFrame(A.lat_deg, A.lon_deg).to_geodetic(100.0, 0.0)
    line = LineConfig(kind="ab", a=A, b=GeoPoint(lat_deg=lat, lon_deg=lon))
    rtk = dataclasses.replace(m.guidance.rtk, line=line, bias_file=bias_file)
    return dataclasses.replace(m, guidance=dataclasses.replace(m.guidance, source="fused",
                                                               rtk=rtk))


@pytest.mark.parametrize("body", [
    '{"bias_m": NaN, "bias_sigma_m": 0.01}',
    '{"bias_m": Infinity, "bias_sigma_m": 0.01}',
    '{"bias_m": -Infinity}',
    '{"bias_m": 0.95, "bias_sigma_m": 0.01}',  # beyond a quarter of 0.75 m rows
    '{"bias_m": 0.02, "bias_sigma_m": 0}',
    '{"bias_m": 0.02, "bias_sigma_m": -0.01}',
    '{"bias_m": 0.02, "bias_sigma_m": NaN}',
    '{"bias_m": 0.02, "bias_sigma_m": 1e300}',
    '{"bias_m": "0.02", "bias_sigma_m": 0.01}',
    '{"bias_m": true, "bias_sigma_m": 0.01}',
    '[0.02, 0.01]',
    '{"bias_m": 0.0',
    "\xff\xfe",
])
def test_a_bad_bias_file_is_refused_and_the_filter_starts_from_the_prior(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, body: str) -> None:
    f = tmp_path / "bias.json"
    f.write_text(body, encoding="latin-1")
    m = fused_machine(f)
    with caplog.at_level(logging.WARNING, logger="rowpilot.guidance"):
        guide = FusedGuide(m, detector=None)  # type: ignore[arg-type]
    assert (guide.bias_m, guide.bias_sigma_m) == (0.0, None)
    assert f"bias file {f} refused" in caplog.text
    mem = guide.initial()
    assert isinstance(mem, FusedMemory)
    assert mem.filt.bias_m == 0.0
    assert mem.filt.bias_sigma_m == pytest.approx(m.guidance.fusion.bias_prior_m)


def test_a_good_bias_file_is_used_and_a_folder_is_not_read(tmp_path: Path) -> None:
    f = tmp_path / "bias.json"
    f.write_text('{"bias_m": -0.04, "bias_sigma_m": 0.005}')
    guide = FusedGuide(fused_machine(f), detector=None)  # type: ignore[arg-type]
    assert (guide.bias_m, guide.bias_sigma_m) == (-0.04, 0.005)
    f.write_text('{"bias_m": -0.04, "bias_sigma_m": 1e-9}')  # would freeze the bias
    assert load_bias(f, 0.2) == (-0.04, 1e-4)
    assert load_bias(tmp_path, 0.2) == (0.0, None)  # a folder
    assert load_bias(tmp_path / "absent.json", 0.2) == (0.0, None)
    assert bias_limit_m(load_machine(TRACTOR)) == pytest.approx(0.75 / 4)


@pytest.mark.parametrize(("bias", "sigma"), [
    (math.nan, 0.01), (math.inf, 0.01), (0.95, 0.01), (0.02, 0.0), (0.02, math.nan)])
def test_saving_a_bad_bias_is_refused_and_keeps_the_old_file(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, bias: float, sigma: float) -> None:
    f = tmp_path / "bias.json"
    f.write_text('{"bias_m": 0.03, "bias_sigma_m": 0.01}')
    with pytest.raises(BiasFileError, match="not saved"):
        save_bias(f, bias, sigma, 0.1875)
    guide = FusedGuide(fused_machine(f), detector=None)  # type: ignore[arg-type]
    filt = fusion.initial(guide.m.guidance.fusion, bias, max(sigma, 0.0))
    mem = FusedMemory(filt=dataclasses.replace(filt, initialised=True))
    with caplog.at_level(logging.ERROR, logger="rowpilot.guidance"):
        guide.on_shutdown(mem)  # never raises in the daemon's shutdown
    assert "not saved" in caplog.text
    assert json.loads(f.read_text()) == {"bias_m": 0.03, "bias_sigma_m": 0.01}
    assert not f.with_suffix(".json.tmp").exists()
