"""NMEA parsing against real receiver captures (gpsd regression logs, BSD-2;
pynmeagps test files, BSD-3; see shared/data/PROVENANCE.md), gpsd's own decoded
output, the hand-broken files, and a fuzzer."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.nmea import NmeaError, NmeaReader, checksum, decode, format_sentence, split

from .conftest import ROOT, SHARED_DATA, shared

NMEA_DIR = SHARED_DATA / "nmea"
ALL_LOGS = sorted(NMEA_DIR.glob("*/*.log")) if NMEA_DIR.is_dir() else []
CHK = sorted((NMEA_DIR / "gpsd" / "chk").glob("*.chk")) if NMEA_DIR.is_dir() else []
BINARY_ONLY = {"navcom.log"}  # a Navcom binary-protocol capture: no NMEA to compare
KNOT = 1852 / 3600


def _need_data() -> None:
    shared("nmea")


@pytest.mark.parametrize("path", ALL_LOGS, ids=[p.name for p in ALL_LOGS])
def test_every_capture_parses_and_no_bad_checksum_gets_through(path: Path) -> None:
    r = NmeaReader(accepted=[])
    r.feed(path.read_bytes(), 0)
    r.finish()
    assert r.accepted is not None
    for line in r.accepted:
        text = line.decode("ascii").strip()
        body, ck = text[1:].rsplit("*", 1)
        assert checksum(body) == int(ck, 16), text


def test_there_are_captures() -> None:
    _need_data()
    assert len(ALL_LOGS) > 150


def _gpsd_epochs(chk: Path) -> dict[str, dict[str, object]]:
    """gpsd's last TPV report of each epoch (later sentences refine earlier ones)."""
    last: dict[str, dict[str, object]] = {}
    for line in chk.read_text(errors="replace").splitlines():
        if line.startswith('{"class":"TPV"'):
            t = json.loads(line)
            if "time" in t and "lat" in t:
                last[str(t["time"])[11:23]] = t
    return last


@pytest.mark.parametrize("chk", CHK, ids=[p.name for p in CHK])
def test_agrees_with_gpsd(chk: Path) -> None:
    log = chk.with_suffix("").parent.parent / chk.name[:-4]
    if log.name in BINARY_ONLY:
        pytest.skip(f"{log.name} is a binary-protocol capture; gpsd decodes it, NMEA cannot")
    r = NmeaReader()
    ours = {f.time_utc: f for f in r.feed(log.read_bytes(), 0) + r.finish()}
    ref = _gpsd_epochs(chk)
    assert ref
    matched = 0
    for time_key, t in ref.items():
        f = ours.get(time_key)
        assert f is not None, f"no fix for gpsd's epoch {time_key}"
        matched += 1
        assert f.lat_deg == pytest.approx(t["lat"], abs=1e-7)
        assert f.lon_deg == pytest.approx(t["lon"], abs=1e-7)
        if "speed" in t and f.speed_mps is not None:
            assert f.speed_mps == pytest.approx(t["speed"], abs=0.0005 + 1e-9)  # 3 decimals
        if "track" in t and f.course_deg is not None:
            assert f.course_deg == pytest.approx(t["track"], abs=0.00005 + 1e-9)  # 4 decimals
    assert matched == len(ref)


def test_rtk_capture_has_fixed_and_differential_fixes() -> None:
    r = NmeaReader()
    fixes = r.feed(shared("nmea", "gpsd", "nmea-rtk.log").read_bytes(), 0) + r.finish()
    qualities = {f.quality for f in fixes}
    assert {2, 4} <= qualities
    assert all(f.age_s is not None for f in fixes if f.quality == 4)


def test_float_fix_gst_and_binary_noise() -> None:
    r = NmeaReader()
    data = shared("nmea", "gpsd", "ublox-zed-f9r.log").read_bytes()
    fixes = r.feed(data, 0) + r.finish()
    assert any(f.quality == 5 for f in fixes)
    assert any(f.sigma_lat_m is not None for f in fixes)
    assert r.counters["skipped_bytes"] > 1000  # UBX between the sentences


def test_dual_antenna_heading() -> None:
    r = NmeaReader()
    fixes = r.feed(shared("nmea", "gpsd", "skytraq-PX1172RH_DS.log").read_bytes(), 0)
    assert any(f.heading_deg is not None for f in fixes + r.finish())


@pytest.mark.parametrize(("name", "expected"), [
    ("pygpsdata-nmeabadck.log", ["checksum", None, "checksum"]),
    ("pygpsdata-nmeabadck2.log", [None, "checksum", None]),
    ("pygpsdata-nmeafoo2.log", ["field", None, None]),
])
def test_hand_broken_files_are_rejected_line_by_line(name: str, expected: list[str | None]
                                                     ) -> None:
    lines = shared("nmea", "pynmeagps", name).read_bytes().splitlines()
    for line, want in zip(lines, expected, strict=False):
        if want is None:
            decode(split(line))
        else:
            with pytest.raises(NmeaError) as info:
                decode(split(line))
            assert info.value.reason == want


def test_bad_header_truncated_end_and_unknown_sentence() -> None:
    r = NmeaReader()
    r.feed(shared("nmea", "pynmeagps", "pygpsdata-BADHDR.log").read_bytes(), 0)
    assert r.counters["rejected:checksum"] == 1
    r = NmeaReader()
    r.feed(shared("nmea", "pynmeagps", "pygpsdata-badeof.log").read_bytes(), 0)
    r.finish()
    assert r.counters["rejected:no_checksum"] + r.counters["rejected:truncated"] == 1
    r = NmeaReader()
    r.feed(shared("nmea", "pynmeagps", "pygpsdata-nmeafoo1.log").read_bytes(), 0)
    assert r.counters["ignored"] >= 1 and not any(k.startswith("rejected")
                                                  for k in r.counters)


@pytest.mark.parametrize(("line", "reason"), [
    ("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", "no_checksum"),
    ("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*00", "checksum"),
    ("GPGGA,123519*47", "format"),
])
def test_line_errors(line: str, reason: str) -> None:
    with pytest.raises(NmeaError) as info:
        split(line)
    assert info.value.reason == reason


@pytest.mark.parametrize(("body", "reason"), [
    ("GPGGA,123519,9107.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", "field"),  # lat > 90
    ("GPGGA,123519,4807.038,N,01131.000,E,9,08,0.9,545.4,M,46.9,M,,", "field"),  # quality 9
    ("GPGGA,126519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", "field"),  # minute 65
    ("GPGGA,123519,4807.038,N,01131.000", "truncated"),
    ("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W", None),
    ("GPGGA,123519,4807.038,,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", "field"),
])
def test_field_checks(body: str, reason: str | None) -> None:
    s = split(format_sentence(body))
    if reason is None:
        d = decode(s)
        assert d is not None and d.speed_mps == pytest.approx(22.4 * KNOT)
    else:
        with pytest.raises(NmeaError) as info:
            decode(s)
        assert info.value.reason == reason


def test_truncated_sentence_does_not_merge_with_the_next() -> None:
    good = format_sentence("GPGGA,123519,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,1.0,0001")
    stream = ("$GPGGA,123518,4807.0" + good).encode()
    r = NmeaReader()
    r.feed(stream, 0)
    assert r.counters["rejected:truncated"] == 1 and r.counters["sentences"] == 1
    assert r.latest is not None and r.latest.quality == 4


def test_pynmeagps_generated_sentences_parse_to_the_same_values() -> None:
    from pynmeagps import NMEAMessage

    msg = NMEAMessage("GN", "GGA", 0, time="13:28:19.6", lat=41.57496591, NS="N",
                      lon=-93.750571901, EW="W", quality=4, numSV=12, HDOP=0.6, alt=278.16,
                      altUnit="M", sep=-31.4, sepUnit="M", diffAge=1.2, diffStation=133)
    d = decode(split(msg.serialize()))
    assert d is not None and d.quality == 4
    assert d.lat_deg == pytest.approx(41.57496591, abs=1e-7)
    assert d.lon_deg == pytest.approx(-93.750571901, abs=1e-7)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_bytes_never_raise_anything_else(data: bytes) -> None:
    r = NmeaReader()
    r.feed(data, 0)
    r.finish()


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=90))
def test_fuzz_checksummed_garbage_is_rejected_or_valid(body: str) -> None:
    body = body.replace("$", "").replace("*", "").replace("!", "")
    try:
        d = decode(split(format_sentence("GPGGA," + body)))
    except NmeaError:
        return
    if d is not None and d.lat_deg is not None:
        assert -90 <= d.lat_deg <= 90


def test_gnss_replay_command(tmp_path: Path) -> None:
    log = shared("nmea", "gpsd", "nmea-rtk.log")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "gnss", "--replay", str(log),
                        "--json"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    fixes, summary = lines[:-1], lines[-1]
    assert len(fixes) == summary["fixes"] == 122
    assert set(fixes[0]) == {"time_utc", "lat_deg", "lon_deg", "alt_m", "quality",
                             "speed_mps", "course_deg", "heading_deg", "age_s"}
    assert summary["rejected"] == {}
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "gnss", "--replay",
                        str(shared("nmea", "gpsd", "ublox-zed-f9r.log")), "--json"], cwd=ROOT,
                       capture_output=True, text=True)
    assert json.loads(r.stdout.splitlines()[-1])["rejected"]["truncated"] > 0
