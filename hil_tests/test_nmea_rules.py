"""The NMEA parser's field rules (drivers/nmea.py), one test each, on sentences
written by hand: what a field must look like, its range (a bound is accepted, one
step past it is not), and how each sentence changes the fix."""

from __future__ import annotations

import pytest

from drivers.nmea import (
    Decoded,
    FixAssembler,
    NmeaError,
    NmeaReader,
    decode,
    format_sentence,
    split,
)


def dec(body: str) -> Decoded | None:
    return decode(split(format_sentence(body)))


def reason(body: str) -> str:
    with pytest.raises(NmeaError) as e:
        dec(body)
    return e.value.reason


def avr(yaw: str = "+41.0008", tilt: str = "", tilt_label: str = "", roll: str = "-0.1519",
        roll_label: str = "Roll", quality: str = "3", yaw_label: str = "Yaw",
        time: str = "181059.6") -> str:
    return (f"PTNL,AVR,{time},{yaw},{yaw_label},{tilt},{tilt_label},{roll},{roll_label},"
            f"12.575,{quality},1.4,16")


# ------------------------------------------------------------------ PTNL,AVR (roll)


def test_avr_with_a_resolved_baseline_gives_the_roll_as_sent() -> None:
    d = dec(avr())
    assert d is not None and d.kind == "AVR" and d.talker == "P"
    assert d.roll_deg == -0.1519 and d.valid and d.time_utc == "18:10:59.600"


@pytest.mark.parametrize(("quality", "ok"), [("0", False), ("1", False), ("2", True),
                                             ("3", True), ("4", False), ("9", False)])
def test_avr_roll_counts_only_with_rtk_float_or_fixed(quality: str, ok: bool) -> None:
    d = dec(avr(quality=quality))
    assert d is not None and d.valid is ok and (d.roll_deg == -0.1519) is ok
    if not ok:
        assert d.roll_deg is None


def test_avr_from_an_antenna_pair_along_the_vehicle_has_no_roll() -> None:
    d = dec(avr(tilt="+1.2", tilt_label="Tilt", roll="", roll_label=""))
    assert d is not None and d.roll_deg is None and not d.valid


@pytest.mark.parametrize("kw", [dict(yaw_label="yaw"), dict(tilt_label="Roll"),
                                dict(roll_label="Tilt"), dict(yaw_label="")])
def test_avr_with_wrong_labels_is_refused(kw: dict[str, str]) -> None:
    assert reason(avr(**kw)) == "field"


@pytest.mark.parametrize(("kw", "ok"), [
    (dict(yaw="360"), True), (dict(yaw="-360"), True), (dict(yaw="360.01"), False),
    (dict(yaw="-360.01"), False),
    (dict(tilt="90", tilt_label="Tilt"), True), (dict(tilt="-90", tilt_label="Tilt"), True),
    (dict(tilt="90.1", tilt_label="Tilt"), False), (dict(tilt="-90.1", tilt_label="Tilt"), False),
    (dict(roll="90"), True), (dict(roll="-90"), True), (dict(roll="90.1"), False),
    (dict(roll="-90.1"), False), (dict(quality="10"), False), (dict(quality="x"), False),
    (dict(yaw="abc"), False), (dict(time="256000"), False),
])
def test_avr_fields_are_range_checked(kw: dict[str, str], ok: bool) -> None:
    if ok:
        assert dec(avr(**kw)) is not None
    else:
        assert reason(avr(**kw)) == "field"


def test_avr_roll_bounds_are_passed_on_exactly() -> None:
    d = dec(avr(roll="90"))
    assert d is not None and d.roll_deg == 90.0
    d = dec(avr(roll="-90"))
    assert d is not None and d.roll_deg == -90.0


def test_a_short_avr_is_truncated() -> None:
    assert reason("PTNL,AVR,181059.6,+41.0008,Yaw,,,-0.1519,Roll") == "truncated"


def test_another_trimble_sentence_is_ignored() -> None:
    assert dec("PTNL,GGK,102939.00,051910,5000.97323841,N,00827.62010742,E,5,09,1.9,"
               "EHT150.790,M") is None


# ------------------------------------------------------------------ RMC date


@pytest.mark.parametrize(("date", "want"), [
    ("150626", "2026-06-15"), ("010100", "2000-01-01"), ("311279", "2079-12-31"),
    ("010180", "1980-01-01"), ("311299", "1999-12-31"), ("", None),
])
def test_rmc_dates_are_ddmmyy_with_the_century_split_at_80(date: str, want: str | None
                                                           ) -> None:
    d = dec(f"GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,{date},003.1,W")
    assert d is not None and d.date == want


@pytest.mark.parametrize("date", ["000626", "320626", "150026", "151326", "15062", "1506261",
                                  "15o626"])
def test_rmc_dates_out_of_range_or_malformed_are_refused(date: str) -> None:
    assert reason(f"GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,{date},003.1,W") \
        == "field"


def test_the_date_is_kept_across_sentences() -> None:
    a = FixAssembler()
    rmc = dec("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W")
    gga = dec("GPGGA,123520,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,1.0,0000")
    assert rmc is not None and gga is not None
    a.add(rmc, 1)
    a.add(gga, 2)
    assert a.date == "2026-06-15"


# ------------------------------------------------------------------ RMC validity


def test_a_void_rmc_starts_no_fix() -> None:
    r = NmeaReader()
    fix, _ = r.feed_line(format_sentence(
        "GPRMC,123519,V,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W").encode(), 1)
    assert fix is None and r.latest is None


def test_a_void_rmc_in_a_fix_s_epoch_does_not_change_its_motion() -> None:
    r = NmeaReader()
    r.feed_line(format_sentence(
        "GPRMC,123519,A,4807.038,N,01131.000,E,010.0,084.4,150626,003.1,W,A").encode(), 1)
    fix, _ = r.feed_line(format_sentence(
        "GPRMC,123519,V,4807.038,N,01131.000,E,050.0,184.4,150626,003.1,W").encode(), 2)
    assert fix is not None and fix.course_deg == 84.4


def test_an_rmc_status_other_than_a_v_or_empty_is_refused() -> None:
    assert reason("GPRMC,123519,X,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W") \
        == "field"


def test_the_error_carries_its_reason_and_message() -> None:
    e = NmeaError("field", "date 'x' is not ddmmyy")
    assert e.reason == "field" and str(e) == "date 'x' is not ddmmyy"
