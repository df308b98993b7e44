"""The simulated receiver writes its sentences itself, for speed: byte for byte what
pynmeagps (the independent reference) writes for the same epoch."""

from __future__ import annotations

import datetime

import numpy as np

from drivers.sim.gnss import UTC_BASE, nmea_epoch, nmea_epoch_pynmeagps

QUALITIES = (0, 1, 2, 4, 5, 6)
SIGMAS_M = (0.012, 0.15, 0.5, 1.5, 1e-5, 0.0)


def epochs(n: int, seed: int) -> list[tuple[object, ...]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[object, ...]] = []
    for k in range(n):
        dt = float(rng.uniform(0, 90000)) if k % 3 else round(float(rng.uniform(0, 900)), 1)
        pos = None if k % 40 == 0 else (float(rng.uniform(-89.9, 89.9)),
                                        float(rng.uniform(-179.9, 179.9)),
                                        float(rng.uniform(-100, 3000)))
        out.append((UTC_BASE + datetime.timedelta(seconds=dt), pos,
                    int(rng.choice(QUALITIES)), float(rng.uniform(-6, 6)),
                    float(rng.uniform(0, 360)), float(rng.uniform(0, 99)),
                    float(rng.choice(SIGMAS_M)) if k % 4 else float(rng.uniform(0, 2)),
                    bool(k % 2)))
    return out


EDGES = [
    (UTC_BASE, (0.0, 0.0, 0.0), 4, 0.0, 0.0, 0.0, 0.012, True),
    (UTC_BASE + datetime.timedelta(seconds=86399.999), (-0.5, -0.5, -12.3456), 5, -0.5,
     359.999, 1.05, 0.15, True),
    (UTC_BASE + datetime.timedelta(seconds=3.005), (41.5749, -93.7506, 280.0), 4, 2.5,
     89.99, 1.25, 0.012, False),
    (UTC_BASE, None, 0, 0.0, 0.0, 99.0, 1.0, True),
]


def test_the_receiver_writes_what_pynmeagps_writes() -> None:
    for args in EDGES + epochs(400, 7):
        assert nmea_epoch(*args) == nmea_epoch_pynmeagps(*args), args  # type: ignore[arg-type]
