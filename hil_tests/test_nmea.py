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

from drivers.nmea import (
    FIX_QUALITIES,
    LineSplitter,
    NmeaError,
    NmeaReader,
    checksum,
    decode,
    format_sentence,
    split,
)

from .conftest import ROOT, SHARED_DATA, shared
from .gpsd_compare import compare, log_of, replay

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


#: epochs where rowpilot deliberately differs from gpsd, and why
GPSD_DIFFERENCES = {
    # the capture's first epoch: GGA quality 5 with 12 satellites and RMC status A
    # mode F both say fix; gpsd prints no TPV for it (it reports from its second
    # cycle on, once it knows which sentence ends a cycle)
    ("ublox-zed-f9r.log", "23:14:08.000"): "gpsd reports no first cycle",
}


@pytest.mark.parametrize("chk", CHK, ids=[p.name for p in CHK])
def test_agrees_with_gpsd(chk: Path) -> None:
    """Fix or no fix and the position, epoch by epoch, against gpsd's decoding."""
    log = log_of(chk)
    if log.name in BINARY_ONLY:
        pytest.skip(f"{log.name} is a binary-protocol capture; gpsd decodes it, NMEA cannot")
    c = compare(log, chk)
    assert c.epochs > 0
    known = {t for (name, t) in GPSD_DIFFERENCES if name == log.name}
    assert set(c.only_gpsd) - known == set(), "gpsd has a fix, rowpilot none"
    assert set(c.only_rowpilot) - known == set(), "rowpilot has a fix, gpsd none"
    assert c.position_differs == [] and c.position_share == 1.0
    assert c.agree_fix == c.epochs - len(known & (set(c.only_gpsd) | set(c.only_rowpilot)))


def test_hemisphere_zero_satellite_fixes_are_no_fixes() -> None:
    """Issue 17: hemi.log's GGAs with quality 1 and 0 satellites; gpsd: no fix."""
    fixes, counters = replay(shared("nmea", "gpsd", "hemi.log").read_bytes())
    assert counters["nofix:gga_no_satellites"] == 15
    assert all(f.satellites != 0 for f in fixes) and len(fixes) == 6


@pytest.mark.parametrize("path", ALL_LOGS, ids=[p.name for p in ALL_LOGS])
def test_every_capture_gives_only_real_fixes_and_consistent_counters(path: Path) -> None:
    r = NmeaReader()
    lines = 0
    fixes = []
    data = path.read_bytes()
    for i in range(0, len(data), 200):
        for line in r.splitter.feed(data[i:i + 200]):
            lines += 1
            _fix, done = r.feed_line(line, 0)
            if done is not None:
                fixes.append(done)
    fixes += r.finish()
    c = r.counters
    sp = LineSplitter()  # what the splitter alone rejects (partial and overlong lines)
    list(sp.feed(data))
    sp.flush()
    assert sum(v for k, v in c.items() if k.startswith("rejected:")) - sum(
        v for k, v in sp.counters.items() if k.startswith("rejected:")) \
        + c["sentences"] + c["ignored"] - lines == 0
    assert c["fixes"] == len(fixes)
    for f in fixes:
        assert f.quality in FIX_QUALITIES and f.satellites != 0 and f.has_position, f
    seqs = [f.seq for f in fixes]
    assert seqs == sorted(set(seqs))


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


@pytest.mark.parametrize("kind", [bytes, bytearray, memoryview])
def test_whole_lines_in_any_bytes_like_buffer_parse_as_bytes_do(kind: type) -> None:
    """A chunk of whole lines (a receiver's epoch written at once) in a reader's own
    buffer gives the same fixes and counters as the same bytes."""
    epoch = (format_sentence("GPGGA,123519,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,"
                             "1.0,0001")
             + format_sentence("GPGGA,123520,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,"
                               "1.0,0001")).encode()
    ref, r = NmeaReader(), NmeaReader()
    want = ref.feed(epoch, 0)
    got = r.feed(bytes(epoch) if kind is bytes else kind(bytearray(epoch)), 0)
    assert got == want and r.counters == ref.counters and r.latest == ref.latest
    assert r.counters["sentences"] == 2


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
