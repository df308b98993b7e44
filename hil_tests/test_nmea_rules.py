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
from drivers.samples import GnssFix


def has_fix(f: GnssFix | None) -> bool:
    """The reader's latest is a fix (not None, not the receiver's no-fix report)."""
    return f is not None and f.has_position and f.quality > 0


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
    assert fix is None and not has_fix(r.latest)


def test_a_void_rmc_in_a_fix_s_epoch_withdraws_the_fix() -> None:
    r = NmeaReader()
    r.feed_line(format_sentence(
        "GPRMC,123519,A,4807.038,N,01131.000,E,010.0,084.4,150626,003.1,W,A").encode(), 1)
    assert r.latest is not None
    fix, _ = r.feed_line(format_sentence(
        "GPRMC,123519,V,4807.038,N,01131.000,E,050.0,184.4,150626,003.1,W").encode(), 2)
    assert fix is None and not has_fix(r.latest) and r.finish() == []
    assert r.counters["disagree:fix"] == 1 and r.counters["nofix:rmc_status_V"] == 1


def test_an_rmc_status_other_than_a_v_or_empty_is_refused() -> None:
    assert reason("GPRMC,123519,X,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W") \
        == "field"


def test_the_error_carries_its_reason_and_message() -> None:
    e = NmeaError("field", "date 'x' is not ddmmyy")
    assert e.reason == "field" and str(e) == "date 'x' is not ddmmyy"


# ------------------------------------------------------------------ every field, golden


def test_gga_fields_land_where_they_belong() -> None:
    d = dec("GNGGA,123519.25,4807.0380,N,01131.5000,W,4,12,0.9,545.4,M,46.9,M,1.5,0000")
    assert d == Decoded("GN", "GGA", time_utc="12:35:19.250", lat_deg=48 + 7.038 / 60,
                        lon_deg=-(11 + 31.5 / 60), quality=4, satellites=12, hdop=0.9,
                        alt_m=545.4, age_s=1.5)


def test_gga_without_quality_is_quality_zero() -> None:
    d = dec("GPGGA,123519,,,,,,,,,M,,M,,")
    assert d is not None and d.quality == 0 and d.lat_deg is None and d.satellites is None


def test_rmc_fields_land_where_they_belong() -> None:
    d = dec("GPRMC,123519,A,4807.038,S,01131.000,E,010.0,084.4,150626,003.1,W,D")
    assert d == Decoded("GP", "RMC", time_utc="12:35:19.000", date="2026-06-15",
                        lat_deg=-(48 + 7.038 / 60), lon_deg=11 + 31.0 / 60,
                        speed_mps=10.0 * 1852 / 3600, course_deg=84.4, quality=2, valid=True)


@pytest.mark.parametrize(("mode", "quality"), [("A", 1), ("D", 2), ("R", 4), ("F", 5),
                                               ("N", 0), ("", None), ("E", 6)])
def test_rmc_mode_gives_the_quality(mode: str, quality: int | None) -> None:
    d = dec(f"GPRMC,123519,A,4807.038,N,01131.000,E,010.0,084.4,150626,003.1,W,{mode}")
    assert d is not None and d.quality == quality


def test_a_void_rmc_decodes_with_quality_zero_and_not_valid() -> None:
    d = dec("GPRMC,123519,V,4807.038,N,01131.000,E,010.0,084.4,150626,003.1,W,A")
    assert d is not None and d.quality == 0 and d.valid is False


def test_vtg_fields_land_where_they_belong() -> None:
    d = dec("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,A")
    assert d == Decoded("GP", "VTG", speed_mps=5.5 * 1852 / 3600, course_deg=54.7, valid=True)


def test_vtg_falls_back_to_km_per_hour_and_mode_n_is_not_valid() -> None:
    d = dec("GPVTG,054.7,T,034.4,M,,N,036.0,K,A")
    assert d is not None and d.speed_mps == pytest.approx(10.0)
    d = dec("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,N")
    assert d is not None and d.valid is False
    d = dec("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K")
    assert d is not None and d.valid is True and d.speed_mps == pytest.approx(5.5 * 1852 / 3600)
    d = dec("GPVTG,,T,,M,,N,,K,A")
    assert d is not None and d.speed_mps is None and d.course_deg is None


def test_gst_fields_land_where_they_belong() -> None:
    d = dec("GPGST,172814.0,0.006,0.023,0.020,273.6,0.011,0.012,0.031")
    assert d == Decoded("GP", "GST", time_utc="17:28:14.000", sigma_lat_m=0.011,
                        sigma_lon_m=0.012, sigma_alt_m=0.031)


def test_hdt_and_ths_give_the_heading() -> None:
    assert dec("GPHDT,274.07,T") == Decoded("GP", "HDT", heading_deg=274.07)
    assert dec("GNTHS,77.52,A") == Decoded("GN", "THS", heading_deg=77.52, valid=True)
    assert dec("GNTHS,77.52,E") == Decoded("GN", "THS", heading_deg=77.52, valid=True)
    for mode in ("V", "M", "S", ""):
        assert dec(f"GNTHS,77.52,{mode}") == Decoded("GN", "THS", heading_deg=None, valid=False)


@pytest.mark.parametrize(("body", "n"), [
    ("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,", 13),
    ("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,150626", 9),
    ("GPVTG,054.7,T,034.4,M,005.5,N,010.2", 7),
    ("GPGST,172814.0,0.006,0.023,0.020,273.6,0.011,0.012", 7),
    ("GPHDT,274.07", 1), ("GNTHS,77.52", 1),
])
def test_a_sentence_short_of_its_fields_is_truncated(body: str, n: int) -> None:
    with pytest.raises(NmeaError) as e:
        dec(body)
    assert e.value.reason == "truncated" and f"has {n} fields" in str(e.value)


def test_unknown_and_proprietary_kinds_are_ignored() -> None:
    assert dec("GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00") is None
    assert dec("PUBX,00,081350.00,4717.113210,N") is None
    assert dec("GYOACC,1,2") is None


# field bounds: (sentence with {} in the field, field label, values accepted, refused)
BOUNDS = [
    ("GPGGA,123519,4807.038,N,01131.000,E,{},08,0.9,545.4,M,46.9,M,1.0,0000", "quality",
     ["0", "8"], ["9", "x"]),
    ("GPGGA,123519,4807.038,N,01131.000,E,1,{},0.9,545.4,M,46.9,M,1.0,0000", "satellites",
     ["0", "255"], ["256", "-1"]),
    ("GPGGA,123519,4807.038,N,01131.000,E,1,08,{},545.4,M,46.9,M,1.0,0000", "hdop",
     ["0", "100"], ["100.01", "-0.1"]),
    ("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,{},M,46.9,M,1.0,0000", "altitude",
     ["-2000", "100000"], ["-2000.1", "100000.1"]),
    ("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,{},0000", "age",
     ["0", "1000000"], ["-1", "1000001", "nan"]),
    ("GPRMC,123519,A,4807.038,N,01131.000,E,{},084.4,150626,003.1,W", "speed",
     ["0", "1000"], ["1000.1", "-1"]),
    ("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,{},150626,003.1,W", "course",
     ["0", "360"], ["360.1", "-0.1"]),
    ("GPVTG,054.7,T,034.4,M,{},N,010.2,K,A", "speed", ["0", "1000"], ["1000.5"]),
    ("GPVTG,054.7,T,034.4,M,,N,{},K,A", "speed", ["0", "2000"], ["2000.5"]),
    ("GPVTG,{},T,034.4,M,005.5,N,010.2,K,A", "course", ["0", "360"], ["361"]),
    ("GPGST,172814.0,0.006,0.023,0.020,273.6,{},0.012,0.031", "sigma lat",
     ["0", "1000000"], ["-0.1", "1000001"]),
    ("GPGST,172814.0,0.006,0.023,0.020,273.6,0.011,{},0.031", "sigma lon",
     ["0", "1000000"], ["-0.1", "1000001"]),
    ("GPGST,172814.0,0.006,0.023,0.020,273.6,0.011,0.012,{}", "sigma alt",
     ["0", "1000000"], ["-0.1", "1000001"]),
    ("GPHDT,{},T", "heading", ["0", "360"], ["360.5", "-1"]),
    ("GNTHS,{},A", "heading", ["0", "360"], ["360.5"]),
]


@pytest.mark.parametrize(("template", "label", "ok", "bad"), BOUNDS)
def test_every_number_is_range_checked_and_the_error_names_its_field(
        template: str, label: str, ok: list[str], bad: list[str]) -> None:
    for v in ok:
        assert dec(template.format(v)) is not None
    for v in bad:
        with pytest.raises(NmeaError) as e:
            dec(template.format(v))
        assert e.value.reason == "field"
        assert str(e.value).startswith(f"{label}: "), str(e.value)


@pytest.mark.parametrize(("template", "label", "ok", "bad"), BOUNDS)
def test_the_bounds_are_passed_on_exactly(template: str, label: str, ok: list[str],
                                          bad: list[str]) -> None:
    values = set()
    for v in ok:
        d = dec(template.format(v))
        assert d is not None
        values |= {getattr(d, f) for f in ("quality", "satellites", "hdop", "alt_m", "age_s",
                                           "course_deg", "sigma_lat_m", "sigma_lon_m",
                                           "sigma_alt_m", "heading_deg")}
        values.add(None if d.speed_mps is None else round(d.speed_mps, 9))
    for v in ok:
        num = float(v)
        as_speed = {round(num * 1852 / 3600, 9), round(num * 1000 / 3600, 9)}
        assert num in values or values & as_speed, (v, values)


@pytest.mark.parametrize(("value", "what"), [("x", "quality: 'x' is not an integer"),
                                             ("9", "quality: 9 out of range")])
def test_integer_errors_say_what_and_why(value: str, what: str) -> None:
    with pytest.raises(NmeaError) as e:
        dec(f"GPGGA,123519,4807.038,N,01131.000,E,{value},08,0.9,545.4,M,46.9,M,1.0,0000")
    assert str(e.value) == what


def test_number_errors_say_what_and_why() -> None:
    with pytest.raises(NmeaError) as e:
        dec("GPHDT,abc,T")
    assert str(e.value) == "heading: 'abc' is not a number"
    with pytest.raises(NmeaError) as e:
        dec("GPHDT,400,T")
    assert str(e.value) == "heading: '400' out of range"
    with pytest.raises(NmeaError) as e:
        dec("GPHDT,inf,T")
    assert str(e.value) == "heading: 'inf' is not a number"


# ------------------------------------------------------------------ angles and times


@pytest.mark.parametrize(("value", "hemi", "want"), [
    ("4807.038", "N", 48 + 7.038 / 60), ("4807.038", "S", -(48 + 7.038 / 60)),
    ("9000.000", "N", 90.0), ("0000.000", "S", -0.0), ("4807", "N", 48 + 7 / 60),
    ("4859.9999", "N", 48 + 59.9999 / 60),
])
def test_latitudes_are_ddmm_mmm_with_their_hemisphere(value: str, hemi: str, want: float
                                                      ) -> None:
    d = dec(f"GPGGA,123519,{value},{hemi},01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000")
    assert d is not None and d.lat_deg == pytest.approx(want, abs=1e-12)


@pytest.mark.parametrize(("value", "hemi", "msg"), [
    ("4860.000", "N", "latitude: 60.0 minutes"), ("9000.001", "N", "latitude: 90.0000"),
    ("4807.038", "E", "latitude: hemisphere 'E'"), ("4807.038", "", "latitude: value and"),
    ("", "N", "latitude: value and"), ("480.7038", "N", "latitude: '480.7038' is not ddmm"),
    ("48a7.038", "N", "latitude: '48a7.038' is not"), ("4807.03x", "N", "latitude: '4807.03x'"),
])
def test_bad_latitudes_are_refused_saying_why(value: str, hemi: str, msg: str) -> None:
    with pytest.raises(NmeaError) as e:
        dec(f"GPGGA,123519,{value},{hemi},01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000")
    assert e.value.reason == "field" and str(e.value).startswith(msg), str(e.value)


@pytest.mark.parametrize(("value", "hemi", "want"), [
    ("18000.000", "E", 180.0), ("18000.000", "W", -180.0), ("00130.000", "W", -1.5),
])
def test_longitudes_are_dddmm_mmm_to_180(value: str, hemi: str, want: float) -> None:
    d = dec(f"GPGGA,123519,4807.038,N,{value},{hemi},1,08,0.9,545.4,M,46.9,M,1.0,0000")
    assert d is not None and d.lon_deg == pytest.approx(want)


@pytest.mark.parametrize(("value", "hemi"), [("18000.001", "E"), ("1130.000", "E"),
                                             ("01131.000", "N")])
def test_bad_longitudes_are_refused(value: str, hemi: str) -> None:
    with pytest.raises(NmeaError) as e:
        dec(f"GPGGA,123519,4807.038,N,{value},{hemi},1,08,0.9,545.4,M,46.9,M,1.0,0000")
    assert e.value.reason == "field" and str(e.value).startswith("longitude: ")


@pytest.mark.parametrize(("value", "want"), [
    ("000000", "00:00:00.000"), ("235960", "23:59:60.000"), ("123519.5", "12:35:19.500"),
    ("123519.9996", "12:35:19.999"), ("123519.0004", "12:35:19.000"), ("", None),
])
def test_times_are_hhmmss_with_leap_seconds_and_milliseconds(value: str, want: str | None
                                                             ) -> None:
    d = dec(f"GPGST,{value},0.006,0.023,0.020,273.6,0.011,0.012,0.031")
    assert d is not None and d.time_utc == want


@pytest.mark.parametrize("value", ["240000", "236000", "235961", "12351", "1235190",
                                   "12351a", "123519.x"])
def test_bad_times_are_refused(value: str) -> None:
    with pytest.raises(NmeaError) as e:
        dec(f"GPGST,{value},0.006,0.023,0.020,273.6,0.011,0.012,0.031")
    assert e.value.reason == "field" and str(e.value).startswith("time ")


# ------------------------------------------------------------------ sentences


@pytest.mark.parametrize(("line", "reason"), [
    (b"GPHDT,1,T*00", "format"), (b"$GPHDT,1,T", "no_checksum"), (b"$GPHDT,1,T*0", "checksum"),
    (b"$GPHDT,1,T*0G", "checksum"), (b"$GPHDT,1,T*000", "checksum"),
    (b"$GPHDT,1,T*FF", "checksum"), (b"$GP\xffHDT,1,T*00", "charset"),
    (b"$GPHDT,1\x07,T*00", "charset"), (format_sentence(",1,T").encode(), "format"),
    (format_sentence("gphdt,1,T").encode(), "format"),
    (format_sentence("GP-DT,1,T").encode(), "format"),
])
def test_a_sentence_that_is_not_well_formed_is_refused_saying_why(line: bytes, reason: str
                                                                  ) -> None:
    with pytest.raises(NmeaError) as e:
        split(line)
    assert e.value.reason == reason


def test_checksums_are_read_in_either_case_and_lines_end_in_crlf() -> None:
    body = "GPHDT,274.07,T"
    ck = f"{__import__('drivers.nmea', fromlist=['checksum']).checksum(body):02x}"
    assert split(f"${body}*{ck}\r\n".encode()).fields == ("274.07", "T")
    assert split(f"${body}*{ck.upper()}").kind == "HDT"


def test_the_address_gives_talker_and_kind_or_a_vendor_sentence() -> None:
    s = split(format_sentence("GNGGA,1"))
    assert (s.talker, s.kind, s.fields) == ("GN", "GGA", ("1",))
    s = split(format_sentence("PTNL,AVR,1"))
    assert (s.talker, s.kind, s.fields) == ("P", "TNL", ("AVR", "1"))
    s = split(format_sentence("GYOACC,1"))
    assert (s.talker, s.kind) == ("", "GYOACC")


def test_the_checksum_is_the_xor_of_the_body() -> None:
    from drivers.nmea import checksum
    assert checksum("") == 0 and checksum("A") == 0x41 and checksum("AB") == 0x41 ^ 0x42
    assert format_sentence("GPHDT,274.07,T") == "$GPHDT,274.07,T*03\r\n"


def test_the_checksum_of_bytes_is_the_same_xor_at_every_length() -> None:
    import functools
    import operator
    import random

    from drivers.nmea import _xor_bytes, sentence_bytes
    rng = random.Random(3)
    for n in [*range(0, 520), 1000, 4096]:
        data = bytes(rng.randrange(256) for _ in range(n))
        assert _xor_bytes(data) == functools.reduce(operator.xor, data, 0), n
    assert sentence_bytes("GPHDT,274.07,T") == b"$GPHDT,274.07,T*03\r\n"


SPLIT_CASES = [
    "$GPHDT,274.07,T*03", "$GPHDT,274.07,T*3", "$GPHDT,274.07,T*003", "$GPHDT,274.07,T*0g",
    "$GPHDT,274.07,T*13", "$GPHDT,274.07,T*1a", "$gphdt,274.07,T*23", "$GPHDT,274.07,T",
    "GPHDT,274.07,T*03",
    "$GPHDT,274.07,T*03\r\n", "$GPHDT,274!07,T*22", "$GPHDT,274$07,T*27", "$GP*HDT*03",
    "$GPHDT,274.07,\x7f*7C", "$GPHDT,274.07,\tT*0A", "$*00", "$", "", "$,*2C", "$P*50",
    "$PTNL,AVR*31", "$GYOACC,1*2A", "$GPHDT,274.07,T*03 ", " $GPHDT,274.07,T*03",
]


@pytest.mark.parametrize("line", SPLIT_CASES)
def test_a_line_of_bytes_gets_the_answer_of_the_checks_one_by_one(line: str) -> None:
    """split() takes a well-formed line of bytes in one regex; what it answers (the
    sentence, or the error's reason and message) is what the checks one by one give
    for the same text."""
    def answer(x: str | bytes) -> object:
        try:
            s = split(x)
        except NmeaError as exc:
            return exc.reason, str(exc)
        return s.talker, s.kind, s.fields

    assert answer(line.encode("ascii")) == answer(line)


# ------------------------------------------------------------------ the byte stream


def test_the_splitter_cuts_lines_skips_noise_and_counts_it() -> None:
    from drivers.nmea import LineSplitter
    sp = LineSplitter()
    out = list(sp.feed(b"\xb5b\x01$GPHDT,1,T*00\r\n$GP"))
    # the noise, and the LF after the CR that ended the line
    assert out == [b"$GPHDT,1,T*00"] and sp.counters["skipped_bytes"] == 4
    assert sp.bytes_in == 21
    out = list(sp.feed(b"VTG$GPHDT,2,T*00\n"))
    assert out == [b"$GPHDT,2,T*00"] and sp.counters["rejected:truncated"] == 1
    sp.feed(b"")
    list(sp.feed(b"$GPHDT"))
    sp.flush()
    assert sp.counters["rejected:truncated"] == 2
    sp.flush()
    assert sp.counters["rejected:truncated"] == 2  # nothing left to count
    assert list(sp.feed(b"\r\n")) == []  # the partial line was dropped


def test_a_line_longer_than_any_sentence_is_dropped_and_counted() -> None:
    from drivers.nmea import MAX_LINE_BYTES, LineSplitter
    sp = LineSplitter()
    line = b"$" + b"A" * (MAX_LINE_BYTES - 1)
    assert list(sp.feed(line + b"\r\n")) == [line]
    assert list(sp.feed(b"$" + b"A" * MAX_LINE_BYTES + b"\r\n")) == []
    assert sp.counters["rejected:too_long"] == 1
    assert list(sp.feed(b"$GPHDT,1,T*00\r\n")) == [b"$GPHDT,1,T*00"]


def test_the_reader_counts_what_it_accepts_ignores_and_rejects() -> None:
    r = NmeaReader(accepted=[])
    gga = format_sentence("GPGGA,123519,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,1.0,0")
    gsv = format_sentence("GPGSV,1,1,00")
    r.feed((gga + gsv + "$GPHDT,1,T*00\r\n").encode(), 5)
    c = r.counters
    assert (c["sentences"], c["ignored"], c["rejected:checksum"]) == (1, 1, 1)
    assert r.accepted == [gga.strip().encode()]
    assert r.latest is not None and r.latest.t_rx_ns == 5 and c["fixes"] == 0
    gga2 = gga.replace("123519", "123520")
    done = r.feed(format_sentence(gga2[1:gga2.index("*")]).encode(), 6)
    assert len(done) == 1 and done[0].time_utc == "12:35:19.000" and c["fixes"] == 1
    last = r.finish()
    assert [f.time_utc for f in last] == ["12:35:20.000"] and c["fixes"] == 2
    assert r.finish() == []


# ------------------------------------------------------------------ epochs


def sentence(body: str) -> Decoded:
    d = dec(body)
    assert d is not None
    return d


GGA = "GNGGA,{t},4807.0380,N,01131.5000,E,4,12,0.9,545.4,M,46.9,M,1.5,0000"
RMC = "GNRMC,{t},A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R"
GST = "GNGST,{t},0.006,0.023,0.020,273.6,0.011,0.012,0.031"


def test_gga_starts_the_epoch_and_rmc_of_the_same_epoch_adds_the_motion() -> None:
    a = FixAssembler()
    fix, done = a.add(sentence(GGA.format(t="120000")), 7)
    assert done is None and fix is not None and fix.seq == 1 and fix.t_rx_ns == 7
    assert (fix.quality, fix.satellites, fix.hdop, fix.age_s, fix.alt_m) == (4, 12, 0.9, 1.5,
                                                                             545.4)
    assert fix.speed_mps is None and fix.talker == "GN"
    fix, done = a.add(sentence(RMC.format(t="120000")), 8)
    # a changed fix is a new sample (its own seq), received when the epoch began
    assert done is None and fix is not None and fix.seq == 2 and fix.t_rx_ns == 7
    assert fix.speed_mps == pytest.approx(10.0 * 1852 / 3600) and fix.course_deg == 84.4
    assert fix.lat_deg == pytest.approx(48 + 7.038 / 60)  # GGA's position stays
    assert fix.quality == 4


def test_rmc_starts_the_epoch_and_gga_of_the_same_epoch_takes_over_the_position() -> None:
    a = FixAssembler()
    fix, _ = a.add(sentence(RMC.format(t="120000")), 1)
    assert fix is not None and fix.quality == 4 and fix.course_deg == 84.4
    assert fix.lat_deg == pytest.approx(48 + 7.0381 / 60) and fix.satellites is None
    fix, _ = a.add(sentence(GGA.format(t="120000").replace("GNGGA", "GPGGA")), 2)
    assert fix is not None and fix.lat_deg == pytest.approx(48 + 7.038 / 60)
    assert (fix.satellites, fix.hdop, fix.age_s, fix.alt_m, fix.talker) == (12, 0.9, 1.5,
                                                                            545.4, "GP")
    assert fix.course_deg == 84.4  # RMC's motion stays


def test_a_void_rmc_in_the_epoch_withdraws_its_fix() -> None:
    a = FixAssembler()
    a.add(sentence(RMC.format(t="120000")), 1)
    fix, _ = a.add(sentence(RMC.format(t="120000").replace(",A,", ",V,")
                            .replace("084.4", "184.4")), 2)
    assert fix is None and a.fix is None and a.counters["disagree:fix"] == 1


def test_the_next_epoch_completes_the_last_one_with_a_new_sequence_number() -> None:
    a = FixAssembler()
    a.add(sentence(GGA.format(t="120000")), 1)
    a.add(sentence(RMC.format(t="120000")), 2)
    fix, done = a.add(sentence(GGA.format(t="120001")), 3)
    assert done is not None and done.time_utc == "12:00:00.000" and done.course_deg == 84.4
    assert fix is not None and fix.seq == 3 and fix.time_utc == "12:00:01.000"
    assert done.seq == 2  # the RMC revised the first epoch's fix
    assert fix.speed_mps is None  # the last epoch's motion does not carry over
    assert a.finish() is fix and a.finish() is None


def test_a_void_rmc_opening_an_epoch_is_no_fix_but_completes_the_last() -> None:
    a = FixAssembler()
    a.add(sentence(GGA.format(t="120000")), 1)
    fix, done = a.add(sentence(RMC.format(t="120001").replace(",A,", ",V,")), 2)
    assert fix is None and done is not None and done.time_utc == "12:00:00.000"
    assert a.finish() is None


def test_vtg_gives_the_motion_to_the_epoch_it_is_in_only() -> None:
    a = FixAssembler()
    vtg = sentence("GNVTG,054.7,T,034.4,M,005.5,N,010.2,K,A")
    assert a.add(vtg, 1) == (None, None)
    fix, _ = a.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and fix.course_deg is None and fix.speed_mps is None
    fix, _ = a.add(sentence("GNVTG,060.0,T,034.4,M,006.0,N,010.2,K,A"), 3)
    assert fix is not None and fix.course_deg == 60.0
    assert fix.speed_mps == pytest.approx(6.0 * 1852 / 3600)
    assert a.add(sentence("GNVTG,070.0,T,034.4,M,006.0,N,010.2,K,N"), 4) == (None, None)
    assert a.finish() is not None


def test_an_rmc_opening_an_epoch_keeps_its_own_motion_over_an_earlier_vtg() -> None:
    a = FixAssembler()
    a.add(sentence("GNVTG,054.7,T,034.4,M,005.5,N,010.2,K,A"), 1)
    fix, _ = a.add(sentence(RMC.format(t="120000")), 2)
    assert fix is not None and fix.course_deg == 84.4


def test_gst_joins_the_epoch_of_its_time_tag_only() -> None:
    a = FixAssembler()
    assert a.add(sentence(GST.format(t="120000")), 1) == (None, None)
    fix, _ = a.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and (fix.sigma_lat_m, fix.sigma_lon_m, fix.sigma_alt_m) == (
        0.011, 0.012, 0.031)
    a2 = FixAssembler()
    a2.add(sentence(GGA.format(t="120001")), 1)
    assert a2.add(sentence(GST.format(t="120000")), 2) == (None, None)
    fix, _ = a2.add(sentence(GST.format(t="120001")), 3)
    assert fix is not None and fix.sigma_alt_m == 0.031
    fix, _ = a2.add(sentence(GGA.format(t="120002")), 4)
    assert fix is not None and fix.sigma_lat_m is None


def test_a_heading_joins_its_epoch_and_the_next_then_is_gone() -> None:
    a = FixAssembler()
    a.add(sentence(GGA.format(t="120000")), 1)
    fix, _ = a.add(sentence("GNHDT,274.07,T"), 2)
    assert fix is not None and fix.heading_deg == 274.07
    fix, _ = a.add(sentence(GGA.format(t="120001")), 3)
    assert fix is not None and fix.heading_deg == 274.07
    fix, _ = a.add(sentence(GGA.format(t="120002")), 4)
    assert fix is not None and fix.heading_deg is None
    fix, _ = a.add(sentence("GNTHS,10.0,V"), 5)
    assert fix is not None and fix.heading_deg is None
    assert a.add(sentence("GNHDT,1.0,T"), 6)[0] is not None


def test_a_heading_before_any_fix_waits_for_it() -> None:
    a = FixAssembler()
    assert a.add(sentence("GNHDT,274.07,T"), 1) == (None, None)
    fix, _ = a.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and fix.heading_deg == 274.07


def test_a_roll_joins_its_epoch_and_the_next_then_is_gone() -> None:
    a = FixAssembler()
    assert a.add(sentence(avr()), 1) == (None, None)
    fix, _ = a.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and fix.roll_deg == -0.1519
    fix, _ = a.add(sentence(avr(roll="2.5")), 3)
    assert fix is not None and fix.roll_deg == 2.5
    fix, _ = a.add(sentence(GGA.format(t="120001")), 4)
    assert fix is not None and fix.roll_deg == 2.5
    fix, _ = a.add(sentence(GGA.format(t="120002")), 5)
    assert fix is not None and fix.roll_deg is None
    fix, _ = a.add(sentence(avr(quality="1")), 6)
    assert fix is not None and fix.roll_deg is None


# ------------------------------------------------------------------ more of the rules


def test_a_standard_kind_without_a_standard_talker_is_ignored() -> None:
    assert dec("PGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000") is None
    assert dec("GGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000") is None


def test_an_rmc_with_an_empty_status_is_not_valid() -> None:
    d = dec("GPRMC,123519,,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W")
    assert d is not None and d.valid is False and d.quality == 0


def test_an_avr_needs_its_fields_up_to_the_quality_only() -> None:
    d = dec("PTNL,AVR,181059.6,+41.0008,Yaw,,,-0.1519,Roll,12.575,3")
    assert d is not None and d.roll_deg == -0.1519
    with pytest.raises(NmeaError) as e:
        dec("PTNL,AVR,181059.6,+41.0008,Yaw,,,-0.1519,Roll,12.575")
    assert str(e.value) == "PTNL,AVR has 9 fields, needs 10"


@pytest.mark.parametrize(("kw", "msg"), [
    (dict(yaw="400"), "yaw: "), (dict(tilt="95", tilt_label="Tilt"), "tilt: "),
    (dict(roll="95"), "roll: "), (dict(quality="12"), "AVR quality: "),
    (dict(yaw_label="Y"), "PTNL,AVR: the Yaw/Tilt/Roll labels are wrong"),
])
def test_avr_errors_name_their_field(kw: dict[str, str], msg: str) -> None:
    with pytest.raises(NmeaError) as e:
        dec(avr(**kw))
    assert str(e.value).startswith(msg), str(e.value)


def test_a_roll_value_without_its_label_is_not_a_roll() -> None:
    d = dec(avr(roll="1.5", roll_label=""))
    assert d is not None and d.roll_deg is None and not d.valid


def test_an_epoch_opened_by_rmc_keeps_its_speed_and_a_missing_mode_is_quality_one() -> None:
    # status A without a mode field (NMEA < 2.3): a fix, of the least precise kind
    a = FixAssembler()
    fix, _ = a.add(sentence(RMC.format(t="120000").rsplit(",", 1)[0] + ","), 1)
    assert fix is not None and fix.speed_mps == pytest.approx(10.0 * 1852 / 3600)
    assert fix.quality == 1
    fix, _ = a.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and fix.quality == 4 and a.counters["disagree:quality"] == 0


def test_gga_in_an_rmc_epoch_brings_its_quality_and_whole_position() -> None:
    a = FixAssembler()
    a.add(sentence(RMC.format(t="120000").replace(",R", ",A")), 1)
    # (the GGA's extra digits: 0.2 m from the RMC's position, within the tolerance)
    fix, _ = a.add(sentence(GGA.format(t="120000").replace("01131.5000", "01131.5003")), 2)
    assert fix is not None and fix.quality == 4
    assert fix.lon_deg == pytest.approx(11 + 31.5003 / 60)
    assert a.counters["disagree:quality"] == 1  # RMC said A; GGA's quality is the grade
    fix, _ = a.add(sentence(GGA.format(t="120000").replace(",4,12,", ",0,12,")), 3)
    assert fix is None and a.fix is None


def test_gst_in_its_epoch_brings_all_three_sigmas() -> None:
    a = FixAssembler()
    a.add(sentence(GGA.format(t="120001")), 1)
    fix, _ = a.add(sentence(GST.format(t="120001")), 2)
    assert fix is not None
    assert (fix.sigma_lat_m, fix.sigma_lon_m, fix.sigma_alt_m) == (0.011, 0.012, 0.031)


@pytest.mark.parametrize(("line", "reason", "msg"), [
    (b"$GP\xffHDT,1,T*00", "charset", "non-ASCII bytes in the sentence"),
    (b"GPHDT,1,T*00", "format", "does not start with '$'"),
    (b"X$GPHDT,274.07,T*03", "format", "does not start with '$'"),
    (b"$GPHDT,1,T", "no_checksum", "no '*hh' checksum"),
    (b"$GPHDT,274.07,T*03 ", "checksum", "malformed checksum field '03 '"),
    (b"$GPHDT,274.07,T*0X", "checksum", "malformed checksum field '0X'"),
    (b"$GPHDT,1*,T*03", "charset", "control or reserved character in the sentence"),
    (b"$GPHDT,1\x7f,T*00", "charset", "control or reserved character in the sentence"),
])
def test_each_malformed_line_is_refused_with_its_reason_and_words(line: bytes, reason: str,
                                                                  msg: str) -> None:
    with pytest.raises(NmeaError) as e:
        split(line)
    assert (e.value.reason, str(e.value)) == (reason, msg)


def test_a_tilde_is_printable_ascii_and_lowercase_checksums_are_read() -> None:
    from drivers.nmea import checksum
    body = "GPHDT,1~,T"
    assert split(f"${body}*{checksum(body):02X}").fields == ("1~", "T")
    body = next(b for b in (f"GPHDT,{i},T" for i in range(100))
                if any(c in "abcdef" for c in f"{checksum(b):02x}"))
    assert split(f"${body}*{checksum(body):02x}").kind == "HDT"


def test_a_vendor_sentence_keeps_all_its_fields() -> None:
    assert split(format_sentence("GYOACC,1,2")).fields == ("1", "2")


def test_rmc_position_errors_name_the_field() -> None:
    for body, label in (("GPRMC,123519,A,9100.000,N,01131.000,E,022.4,084.4,150626,003.1,W",
                         "latitude: "),
                        ("GPRMC,123519,A,4807.038,N,18100.000,E,022.4,084.4,150626,003.1,W",
                         "longitude: ")):
        with pytest.raises(NmeaError) as e:
            dec(body)
        assert str(e.value).startswith(label)


def test_only_the_first_character_of_a_mode_field_is_the_mode() -> None:
    d = dec("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,150626,003.1,W,DS")
    assert d is not None and d.quality == 2
    d = dec("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,NS")
    assert d is not None and d.valid is False


def test_the_stream_counters_add_up() -> None:
    from drivers.nmea import MAX_LINE_BYTES, LineSplitter
    sp = LineSplitter()
    list(sp.feed(b"$GP"))
    list(sp.feed(b"$GP$GP\r\n"))
    assert sp.bytes_in == 11 and sp.counters["rejected:truncated"] == 2
    for _ in range(2):
        list(sp.feed(b"$" + b"A" * (MAX_LINE_BYTES + 1) + b"\r\n"))
    assert sp.counters["rejected:too_long"] == 2
    r = NmeaReader()
    gsv = format_sentence("GPGSV,1,1,00")
    for t in ("120000", "120001", "120002"):
        r.feed((format_sentence(GGA.format(t=t)) + gsv + "$GPHDT,1,T*00\r\n").encode(), 1)
    c = r.counters
    assert (c["sentences"], c["ignored"], c["rejected:checksum"], c["fixes"]) == (3, 3, 3, 2)


# ------------------------------------------------------------ issue 17: only real, fresh fixes

GGA_T = "GNGGA,{t},4807.0380,N,01131.5000,E,{q},{n},0.9,545.4,M,46.9,M,1.5,0000"


def feed(r: NmeaReader, *bodies: str) -> list[object]:
    out: list[object] = []
    for b in bodies:
        out += r.feed(format_sentence(b).encode(), 0)
    return out


@pytest.mark.parametrize("value", ["1_0", " 1", "1 ", "1e3", "1E3", "inf", "nan", "+1", "0x1A",
                                   "1.2.3", ".", "", "\u0661\u0662", "1\u0660", "-", "+"])
def test_numbers_follow_the_nmea_grammar_not_python_s(value: str) -> None:
    from drivers.nmea import _float
    if value == "":
        assert _float(value, "hdop", 0, 100) is None
        return
    with pytest.raises(NmeaError) as e:
        _float(value, "hdop", 0, 100)
    assert str(e.value) == f"hdop: {value!r} is not a number"


@pytest.mark.parametrize(("value", "want"), [("10", 10.0), ("1.5", 1.5), ("1.", 1.0),
                                             (".5", 0.5), ("007", 7.0)])
def test_plain_decimals_are_read(value: str, want: float) -> None:
    from drivers.nmea import _float
    assert _float(value, "hdop", 0, 100) == want


def test_a_sign_only_where_the_field_can_be_negative() -> None:
    assert reason("GPHDT,+1,T") == "field"  # a heading has no sign
    d = dec("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,-5.5,M,46.9,M,1.0,0000")
    assert d is not None and d.alt_m == -5.5
    d = dec("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,+5.5,M,46.9,M,1.0,0000")
    assert d is not None and d.alt_m == 5.5
    assert dec(avr(yaw="+41.0008")) is not None
    assert reason(avr(yaw="+-41.0")) == "field"


@pytest.mark.parametrize("body", [
    "GPGGA,123519,4807.038,N,01131.000,E,\u0664,08,0.9,545.4,M,46.9,M,1.0,0000",  # quality
    "GPGGA,123519,4807.038,N,01131.000,E,1,\u0660\u0668,0.9,545.4,M,46.9,M,1.0,0000",  # sats
    "GPGGA,12351\u0669,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000",  # time
    "GPGGA,123519,480\u0667.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,1.0,0000",  # latitude
    "GPGGA,123519,4807.038,N,01131.000,E,1,08,1_0,545.4,M,46.9,M,1.0,0000",  # hdop
    "GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,15062\u0666,003.1,W",  # date
    "GPHDT,1e2,T",
])
def test_unicode_digits_and_python_spellings_are_refused_in_every_field(body: str) -> None:
    # split() refuses non-ASCII in a line; the field parsers must refuse it on their own
    from drivers.nmea import Sentence
    parts = body.split(",")
    s = Sentence(parts[0][:2], parts[0][2:], tuple(parts[1:]))
    with pytest.raises(NmeaError) as e:
        decode(s)
    assert e.value.reason == "field"


def test_a_date_that_does_not_exist_is_refused() -> None:
    assert reason("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310426,003.1,W") \
        == "field"


@pytest.mark.parametrize(("q", "n", "why"), [
    ("0", "08", "gga_quality_0"), ("6", "08", "gga_quality_6"), ("7", "08", "gga_quality_7"),
    ("8", "08", "gga_quality_8"), ("1", "00", "gga_no_satellites"),
    ("4", "0", "gga_no_satellites"),
])
def test_a_gga_that_is_not_a_fix_gives_none(q: str, n: str, why: str) -> None:
    r = NmeaReader()
    assert feed(r, GGA_T.format(t="120000", q=q, n=n), GGA_T.format(t="120001", q=q, n=n)) == []
    assert not has_fix(r.latest) and r.finish() == [] and r.counters["fixes"] == 0
    assert r.counters[f"nofix:{why}"] == 2


@pytest.mark.parametrize(("q", "n"), [("1", "04"), ("2", ""), ("4", "12"), ("5", "08"),
                                      ("3", "05")])
def test_a_gga_fix_with_satellites_or_without_the_field_is_a_fix(q: str, n: str) -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="120000", q=q, n=n))
    assert r.latest is not None and r.latest.quality == int(q)


def test_losing_the_fix_clears_the_latest_at_once() -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="120000", q="4", n="12"))
    assert r.latest is not None
    done = feed(r, GGA_T.format(t="120001", q="0", n="00"))
    assert [f.time_utc for f in done] == ["12:00:00.000"] and not has_fix(r.latest)  # type: ignore[attr-defined]


@pytest.mark.parametrize("rmc", [
    "GNRMC,120000,V,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R",
    "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,N",
    "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,E",
    "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,M",
    "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,S",
    "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R,U",
])
@pytest.mark.parametrize("rmc_first", [True, False])
def test_gga_says_fix_rmc_says_none_in_one_epoch_no_fix_wins(rmc: str, rmc_first: bool
                                                              ) -> None:
    gga = GGA_T.format(t="120000", q="4", n="12")
    r = NmeaReader()
    feed(r, *((rmc, gga) if rmc_first else (gga, rmc)))
    assert not has_fix(r.latest) and r.finish() == []
    assert r.counters["disagree:fix"] == 1 and r.counters["fixes"] == 0


@pytest.mark.parametrize("nav", ["S", "C", "V", ""])
def test_rmc_navigational_status_other_than_unsafe_keeps_the_fix(nav: str) -> None:
    r = NmeaReader()
    feed(r, f"GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R,{nav}")
    assert r.latest is not None and r.latest.quality == 4
    assert reason("GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R,X") \
        == "field"


def test_a_gsa_without_a_fix_withdraws_the_epoch_s_fix() -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="120000", q="1", n="05"), "GNGSA,A,3,01,02,03,04,05,,,,,,,,2.0,1.0,1.7")
    assert r.latest is not None
    feed(r, "GNGSA,A,1,,,,,,,,,,,,,99.99,99.99,99.99")
    assert not has_fix(r.latest) and r.counters["disagree:fix"] == 1
    assert reason("GNGSA,A,4,,,,,,,,,,,,,1,1,1") == "field"


@pytest.mark.parametrize(("mode", "q", "fix"), [
    ("RR", 4, True), ("AN", 1, True), ("NA", 1, True), ("NN", 0, False), ("FR", 4, True),
    ("DF", 5, True), ("EN", 6, False), ("NNNN", 0, False), ("A", 1, True), ("MS", 7, False),
])
def test_gns_is_decoded_with_its_best_constellation_s_mode(mode: str, q: int, fix: bool) -> None:
    body = f"GNGNS,120000.00,4807.0380,N,01131.5000,E,{mode},12,0.9,545.4,46.9,1.5,0000,V"
    d = dec(body)
    assert d is not None and d.kind == "GNS" and d.quality == q and (d.no_fix is None) is fix
    assert d.lat_deg == pytest.approx(48 + 7.038 / 60) and d.satellites == 12
    assert d.alt_m == 545.4 and d.age_s == 1.5 and d.hdop == 0.9
    r = NmeaReader()
    feed(r, body)
    assert has_fix(r.latest) is fix


def test_gns_status_sats_and_mode_characters_are_checked() -> None:
    gns = "GNGNS,120000.00,4807.0380,N,01131.5000,E,{m},{n},0.9,545.4,46.9,,,{s}"
    assert dec(gns.format(m="AA", n="00", s="S")).no_fix == "gns_no_satellites"  # type: ignore[union-attr]
    assert dec(gns.format(m="AA", n="08", s="U")).no_fix == "gns_unsafe"  # type: ignore[union-attr]
    assert reason(gns.format(m="AX", n="08", s="S")) == "field"
    assert reason(gns.format(m="AA", n="08", s="Q")) == "field"
    assert reason("GNGNS,120000.00,4807.0380,N,01131.5000,E,AA,08,0.9,545.4,46.9") == \
        "truncated"


def test_a_stale_epoch_is_rejected_and_does_not_become_the_newest_fix() -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="120001", q="4", n="12"))
    newest = r.latest
    for old in ("120000", "115959.9", "060000"):
        fix, _ = r.feed_line(format_sentence(GGA_T.format(t=old, q="4", n="12")).encode(), 0)
        assert fix is None and r.latest is newest
    assert r.counters["rejected:stale_epoch"] == 3 and r.counters["sentences"] == 1
    fix, _ = r.feed_line(format_sentence(GGA_T.format(t="120001", q="4", n="12")).encode(), 0)
    assert fix is not None and fix.seq == newest.seq  # type: ignore[union-attr]  # the same epoch refines
    assert r.finish()[0].seq == 1


def test_a_stale_rmc_with_its_date_is_rejected() -> None:
    r = NmeaReader()
    feed(r, "GNRMC,120000,A,4807.0381,N,01131.5001,E,010.0,084.4,150626,003.1,W,R")
    feed(r, "GNRMC,130000,A,4807.0381,N,01131.5001,E,010.0,084.4,140626,003.1,W,R")
    assert r.counters["rejected:stale_epoch"] == 1 and r.latest is not None
    assert r.latest.time_utc == "12:00:00.000"
    feed(r, "GNRMC,110000,A,4807.0381,N,01131.5001,E,010.0,084.4,160626,003.1,W,R")
    assert r.latest.time_utc == "11:00:00.000"  # the next day: newer


@pytest.mark.parametrize(("date1", "date2"), [("", ""), ("150626", "160626")])
def test_the_midnight_rollover_is_a_new_epoch(date1: str, date2: str) -> None:
    r = NmeaReader()
    rmc = "GNRMC,{t},A,4807.0381,N,01131.5001,E,010.0,084.4,{d},003.1,W,R"
    feed(r, rmc.format(t="235959.90", d=date1), GGA_T.format(t="235959.90", q="4", n="12"))
    done = feed(r, GGA_T.format(t="000000.00", q="4", n="12"), rmc.format(t="000000.00", d=date2))
    assert [f.time_utc for f in done] == ["23:59:59.900"]  # type: ignore[attr-defined]
    assert r.latest is not None and r.latest.time_utc == "00:00:00.000"
    assert not any(k.startswith("rejected") for k in r.counters)
    # and then yesterday's evening is stale, not "later in the day"
    feed(r, GGA_T.format(t="235959.80", q="4", n="12"))
    assert r.counters["rejected:stale_epoch"] == 1 and r.latest.time_utc == "00:00:00.000"


def test_far_from_midnight_an_earlier_time_is_no_rollover() -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="203000", q="4", n="12"), GGA_T.format(t="003000", q="4", n="12"))
    assert r.counters["rejected:stale_epoch"] == 1


def test_a_reset_receiver_clock_is_followed_after_resync_epochs() -> None:
    from drivers.nmea import RESYNC_EPOCHS
    r = NmeaReader()
    feed(r, GGA_T.format(t="200000", q="1", n="05"))
    for i in range(RESYNC_EPOCHS - 1):
        feed(r, GGA_T.format(t=f"1000{i:02d}", q="1", n="05"))
        assert r.latest is not None and r.latest.time_utc == "20:00:00.000"
    feed(r, GGA_T.format(t=f"1000{RESYNC_EPOCHS - 1:02d}", q="1", n="05"))
    assert r.counters["epoch_resync"] == 1 and r.latest is not None
    assert r.latest.time_utc == f"10:00:{RESYNC_EPOCHS - 1:02d}.000"
    assert r.counters["rejected:stale_epoch"] == RESYNC_EPOCHS - 1


def test_a_no_fix_epoch_s_time_does_not_move_the_clock() -> None:
    # a receiver at cold boot reports its clock's guess with status V (rgm3800.log)
    r = NmeaReader()
    feed(r, GGA_T.format(t="102500", q="1", n="05"),
         "GPRMC,235952.953,V,0000.0000,N,00000.0000,E,,,,,,N",
         GGA_T.format(t="102501", q="1", n="05"))
    assert r.latest is not None and r.latest.time_utc == "10:25:01.000"


def test_a_fix_without_a_time_is_rejected() -> None:
    r = NmeaReader()
    feed(r, GGA_T.format(t="", q="4", n="12"))
    assert not has_fix(r.latest) and r.counters["rejected:no_time"] == 1
    assert r.counters["sentences"] == 0


def test_feed_never_raises_on_each_line_of_a_rule_mix() -> None:
    r = NmeaReader()
    lines = [GGA_T.format(t=t, q=q, n=n) for t in ("235959", "000000", "120000", "")
             for q in ("0", "1", "4", "6") for n in ("", "00", "12")]
    feed(r, *lines)
    r.finish()
    c = r.counters
    assert c["sentences"] + sum(v for k, v in c.items() if k.startswith("rejected:")) \
        == len(lines)


def test_a_receiver_without_a_fix_reports_so_once_per_epoch() -> None:
    """A receiver that talks but has no fix is not a silent one: each no-fix epoch
    gives one quality-0 sample without a position (a new seq, so the input stays
    alive), never a fix and never a completed epoch."""
    r = NmeaReader()
    seqs = []
    for t in ("120000", "120001"):
        for _ in range(2):  # the same epoch twice: one report
            r.feed(format_sentence(f"GNGGA,{t}.00,,,,,0,00,99.99,,,,,,").encode(), 0)
            assert r.latest is not None and r.latest.quality == 0
            assert not r.latest.has_position and r.latest.time_utc == f"12:00:0{t[-1]}.000"
            seqs.append(r.latest.seq)
    assert seqs[0] == seqs[1] and seqs[2] == seqs[3] and seqs[2] > seqs[0]
    assert r.finish() == [] and r.counters["fixes"] == 0


def test_every_revision_of_an_epoch_is_a_new_sample() -> None:
    """A sentence that changes the epoch's fix gives it a new seq (a consumer that
    checks "new" by seq, or records a sample once per seq, sees every version); one
    that changes nothing keeps it."""
    a = FixAssembler()
    f1, _ = a.add(sentence(GGA.format(t="120000")), 1)
    f2, _ = a.add(sentence(GGA.format(t="120000")), 2)  # the same again: no change
    f3, _ = a.add(sentence(GST.format(t="120000")), 3)
    assert f1 is not None and f2 is not None and f3 is not None
    assert f2.seq == f1.seq and f3.seq == f1.seq + 1 and f3.sigma_lat_m == 0.011


def test_two_positions_for_one_epoch_are_no_fix() -> None:
    """GP and GN talkers (or a spliced sentence) with the same time and positions
    more than EPOCH_POSITION_TOLERANCE_M apart: which is right is unknown."""
    from drivers.nmea import EPOCH_POSITION_TOLERANCE_M

    a = FixAssembler()
    a.add(sentence(GGA.format(t="120000")), 1)
    far = GGA.format(t="120000").replace("4807.0380", "4807.0500")  # 22 m north
    fix, _ = a.add(sentence(far.replace("GNGGA", "GPGGA")), 2)
    assert fix is None and a.fix is None and a.counters["disagree:position"] == 1
    assert EPOCH_POSITION_TOLERANCE_M < 22
    # within the tolerance (an RMC's coarser minutes): refined
    b = FixAssembler()
    b.add(sentence(RMC.format(t="120000")), 1)
    fix, _ = b.add(sentence(GGA.format(t="120000")), 2)
    assert fix is not None and b.counters["disagree:position"] == 0


def test_every_fix_carries_the_count_of_epochs_not_rtk_fixed() -> None:
    """Float epochs between two reads of the newest fix are not lost: the count grows."""
    r = NmeaReader()
    counts = []
    for k, q in enumerate("4545444"):
        feed(r, GGA_T.format(t=f"12000{k}", q=q, n="12"))
        assert r.latest is not None
        counts.append(r.latest.not_fixed_epochs)
    assert counts == [0, 0, 1, 1, 2, 2, 2]


def test_two_full_precision_positions_of_one_epoch_must_agree_closely() -> None:
    """GP and GN GGAs of one epoch 0.2 m apart (both RTK fixed): two answers, no fix;
    an RMC's coarser position may differ from its GGA by its resolution."""
    from drivers.nmea import EPOCH_POSITION_TOLERANCE_PRECISE_M

    a = FixAssembler()
    a.add(sentence(GGA.format(t="120000")), 1)
    near = GGA.format(t="120000").replace("4807.0380", "4807.0381")  # 0.19 m north
    fix, _ = a.add(sentence(near.replace("GNGGA", "GPGGA")), 2)
    assert fix is None and a.counters["disagree:position"] == 1
    assert EPOCH_POSITION_TOLERANCE_PRECISE_M < 0.19
