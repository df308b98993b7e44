"""The simulated receiver writes its sentences itself, for speed: byte for byte what
pynmeagps (the independent reference) writes for the same epoch."""

from __future__ import annotations

import datetime
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from drivers.settings import Antenna
from drivers.sim.gnss import UTC_BASE, SimGnss, nmea_epoch, nmea_epoch_pynmeagps
from drivers.sim.render import Pose
from pipeline.config.scenario import load_scenario
from pipeline.simulation.run import SimRun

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


def test_the_antenna_is_where_the_pose_rotation_puts_it_bit_for_bit() -> None:
    """antenna_world writes part of the rotation out: the same bits as
    ``pose.rotation() @ lever + pose`` (zeros' signs too), level, tilted and turned."""
    rng = np.random.default_rng(11)
    special = (0.0, -0.0, math.pi / 2, -math.pi / 2, math.pi, 1e-300, -1e-17)
    for k in range(4000):
        yaw, roll, pitch = (float(v) for v in rng.uniform(-4, 4, 3) * [1, 0.05, 0.05])
        if k % 3 == 0:
            pitch = special[k // 3 % len(special)]
        if k % 5 == 0:
            roll = special[k // 5 % len(special)]
        if k % 7 == 0:
            yaw = special[k // 7 % len(special)]
        lever = (0.0, 0.0, 0.0) if k % 11 == 0 else tuple(
            float(v) for v in rng.uniform(-3, 3, 3))
        at = (0.0, 0.0, 0.0) if k % 2 else tuple(float(v) for v in rng.uniform(-500, 500, 3))
        pose = Pose(*at, yaw, roll, pitch)
        sim = SimpleNamespace(antenna=Antenna(x_m=lever[0], y_m=lever[1], z_m=lever[2]))
        got = SimGnss.antenna_world(sim, pose)  # type: ignore[arg-type]
        r = (pose.rotation() @ np.array(lever)).tolist()
        want = (pose.x + r[0], pose.y + r[1], pose.z + r[2])
        assert [v.hex() for v in got] == [float(v).hex() for v in want], (pose, lever)


def test_the_direct_link_gives_the_run_the_pty_gives(tmp_path: Path) -> None:
    """``sim.gnss_link: direct`` hands the receiver's bytes to the production driver's
    parser without the pty and its reader thread: the run, GNSS faults included
    (garbage, silence, a jump, RTK float), is the pty's bit for bit."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "config" / "scenarios" / "rtk-ab.yaml").read_text()
    text = text.replace("config/machines/", f"{root}/config/machines/").replace(
        "faults: []", "faults: [{at_s: 3, kind: nmea_garbage, duration_s: 1.5},"
        " {at_s: 6, kind: gnss_silence, duration_s: 0.6},"
        " {at_s: 8, kind: position_jump, jump_m: 0.5, duration_s: 1},"
        " {at_s: 10, kind: rtk_float, duration_s: 2}]")
    scen = tmp_path / "gnss-faults.yaml"
    scen.write_text(text)
    common = ["drive.distance_m=45", "operator.engage_at_s=1.0"]
    wall = {"wall_s", "realtime_factor"}
    results, seen = [], []
    for link in ("pty", "direct"):
        run = SimRun(load_scenario(scen, [*common, f"sim.gnss_link={link}"]))
        fixes: list[object] = []  # every tick's GNSS input, as the step saw it
        run.service.hooks.append(lambda _s, inp, _o, fixes=fixes: fixes.append(inp.fix))
        results.append({k: v for k, v in run.run().items() if k not in wall})
        seen.append(fixes)
    assert results[0]["faults"] and results[0]["steered"]
    assert results[0] == results[1]
    assert len(seen[0]) > 60 and seen[0] == seen[1]


def test_auto_link_is_direct_faster_than_real_time_and_a_pty_at_wall_clock() -> None:
    scen = load_scenario(Path(__file__).resolve().parents[1] / "config" / "scenarios"
                         / "rtk-ab.yaml", [])
    assert scen.config.sim.gnss_link == "auto"
    fast, watched = SimRun(scen), SimRun(scen, realtime=True)
    try:
        assert fast.devices.gnss.fed and fast.world.gnss.sink is not None
        assert not watched.devices.gnss.fed and watched.world.gnss.sink is None
    finally:
        for r in (fast, watched):
            r.world.close()
