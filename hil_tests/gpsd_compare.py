"""Replay a capture through :class:`drivers.nmea.NmeaReader` and compare it
with gpsd's own decoded output of the same capture (``nmea/gpsd/chk/*.chk``,
from the GPSD project's regression tests, BSD-2; see shared/data/PROVENANCE.md).

Epochs are matched by UTC time of day. gpsd has a fix for an epoch when the
last TPV report with that time has ``mode >= 2`` and a latitude and
longitude; it has none when that TPV says ``mode`` 0/1 or when there is no
TPV with that time at all. rowpilot has a fix for an epoch when the reader
completed a fix with that time.

Used by ``hil_tests/test_nmea.py``; run it for the table of shares::

    PYTHONPATH=. python -m hil_tests.gpsd_compare [../shared/data]
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from drivers.nmea import NmeaReader
from drivers.samples import GnssFix

POSITION_TOLERANCE_DEG = 1e-7  # gpsd prints 9 decimals; high-precision NMEA has ~1e-9
REPLAY_CHUNK_BYTES = 200  # fed in serial-sized chunks, as the replay command does


@dataclass(frozen=True)
class GpsdEpoch:
    mode: int
    lat_deg: float | None
    lon_deg: float | None

    @property
    def has_fix(self) -> bool:
        return self.mode >= 2 and self.lat_deg is not None and self.lon_deg is not None


#: where the UTC time is in the sentences gpsd reports a fix from (field after the address)
TIME_FIELD = {"GGA": 1, "RMC": 1, "GNS": 1, "GLL": 5}


def _sentence_time(line: str) -> str | None:
    """``hh:mm:ss.sss`` of a GGA/RMC/GNS/GLL input line in a .chk, else None."""
    fields = line.split("*", 1)[0].split(",")
    i = TIME_FIELD.get(fields[0][3:6])
    if i is None or len(fields) <= i:
        return None
    t = fields[i]
    if len(t) < 6 or not t[:6].isascii() or not t[:6].isdigit():
        return None
    frac = (t[7:] + "000")[:3] if len(t) > 7 else "000"
    return f"{t[0:2]}:{t[2:4]}:{t[4:6]}.{frac}"


def gpsd_epochs(chk: Path) -> dict[str, GpsdEpoch]:
    """gpsd's last TPV report of each epoch (later sentences refine earlier ones).

    A .chk interleaves gpsd's input lines with its reports. A report belongs to
    the epoch of the GGA/RMC/GNS/GLL line it follows, not always to its own
    ``time``: on an RMC with status V gpsd reports "mode 1" with the time of the
    epoch before (unicore-um621.log, 00:07:06). After other lines (a GGA with an
    empty time, ZDA) the report's own time is the epoch.
    """
    last: dict[str, GpsdEpoch] = {}
    epoch: str | None = None
    for line in chk.read_text(errors="replace").splitlines():
        if line.startswith("$"):
            kind = line[3:6]
            if kind in TIME_FIELD or kind == "ZDA":
                epoch = _sentence_time(line)
            continue
        if not line.startswith('{"class":"TPV"'):
            continue
        t = json.loads(line)
        key = epoch if epoch is not None else str(t["time"])[11:23] if "time" in t else None
        if key is None:
            continue
        lat, lon = t.get("lat"), t.get("lon")
        last[key] = GpsdEpoch(int(t.get("mode", 0)), None if lat is None else float(lat),
                              None if lon is None else float(lon))
    return last


def replay(data: bytes) -> tuple[list[GnssFix], Counter[str]]:
    """Every completed fix of a capture and the reader's counters."""
    r = NmeaReader()
    fixes: list[GnssFix] = []
    for i in range(0, len(data), REPLAY_CHUNK_BYTES):
        fixes += r.feed(data[i:i + REPLAY_CHUNK_BYTES], 0)
    fixes += r.finish()
    return fixes, r.counters


@dataclass
class Comparison:
    """Per-capture agreement with gpsd."""

    name: str
    epochs: int = 0  # union of gpsd's and rowpilot's epoch times
    agree_fix: int = 0  # both have a fix, or neither has
    both_fix: int = 0
    position_agree: int = 0  # of both_fix: equal within the tolerance
    only_gpsd: list[str] = field(default_factory=list)  # gpsd fix, rowpilot none
    only_rowpilot: list[str] = field(default_factory=list)  # rowpilot fix, gpsd none
    position_differs: list[str] = field(default_factory=list)

    @property
    def fix_share(self) -> float:
        return self.agree_fix / self.epochs if self.epochs else 1.0

    @property
    def position_share(self) -> float:
        return self.position_agree / self.both_fix if self.both_fix else 1.0


def compare(log: Path, chk: Path) -> Comparison:
    ref = gpsd_epochs(chk)
    fixes, _ = replay(log.read_bytes())
    ours: dict[str, GnssFix] = {}
    for f in fixes:
        if f.time_utc is not None:
            ours[f.time_utc] = f
    c = Comparison(log.name)
    for t in sorted(set(ref) | set(ours)):
        g = ref.get(t)
        gfix = g is not None and g.has_fix
        f = ours.get(t)
        c.epochs += 1
        if gfix != (f is not None):
            (c.only_gpsd if gfix else c.only_rowpilot).append(t)
            continue
        c.agree_fix += 1
        if f is None or g is None:
            continue
        c.both_fix += 1
        assert g.lat_deg is not None and g.lon_deg is not None
        if (f.lat_deg is not None and f.lon_deg is not None
                and abs(f.lat_deg - g.lat_deg) <= POSITION_TOLERANCE_DEG + 1e-12
                and abs(f.lon_deg - g.lon_deg) <= POSITION_TOLERANCE_DEG + 1e-12):
            c.position_agree += 1
        else:
            c.position_differs.append(t)
    return c


def log_of(chk: Path) -> Path:
    """``gpsd/chk/X.log.chk`` -> ``gpsd/X.log``."""
    return chk.parent.parent / chk.name[: -len(".chk")]


def main(argv: list[str]) -> int:
    data = Path(argv[0]) if argv else Path(__file__).resolve().parents[2] / "shared" / "data"
    nmea = data / "nmea"
    if not nmea.is_dir():
        print(f"no captures at {nmea}", file=sys.stderr)
        return 1
    print(f"{'capture':32} {'epochs':>6} {'fix agree':>10} {'both fix':>8} {'pos agree':>10}"
          "  gpsd-only rowpilot-only")
    for chk in sorted((nmea / "gpsd" / "chk").glob("*.chk")):
        c = compare(log_of(chk), chk)
        print(f"{c.name:32} {c.epochs:6d} {c.fix_share:10.1%} {c.both_fix:8d} "
              f"{c.position_share:10.1%}  {len(c.only_gpsd):9d} {len(c.only_rowpilot):13d}")
    totals: Counter[str] = Counter()
    logs = sorted(nmea.glob("*/*.log"))
    for log in logs:
        _fixes, counters = replay(log.read_bytes())
        totals.update(counters)
        totals["captures"] += 1
    print(json.dumps(dict(sorted(totals.items()))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
