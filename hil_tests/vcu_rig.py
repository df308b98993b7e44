"""The host VCU driver against the simulated firmware, under the simulated clock."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.canopen_vcu import CanopenVcu
from drivers.registry import DriverContext
from drivers.samples import SteeringCommand, VcuStatus
from drivers.sim.clock import SimClock
from drivers.sim.vcu import SimulatedVcu, plant_for
from pipeline.config.machine import MachineConfig

from .scenes import TRACTOR, machine

TICK_S = 0.2


@dataclass
class Rig:
    clock: SimClock
    sim: SimulatedVcu
    vcu: CanopenVcu
    machine: MachineConfig
    seq: int = 0
    engage: bool = False
    target_deg: float = 0.0
    host_alive: bool = True
    freeze_counter: bool = False
    fault_reset: bool = False  # the next command carries the fault reset bit (once)

    @property
    def fw(self):  # type: ignore[no-untyped-def]
        return self.sim.firmware

    @property
    def plant(self):  # type: ignore[no-untyped-def]
        return self.sim.plant

    def _host_tick(self, now_ns: int) -> None:
        if not self.host_alive:
            return
        if not self.freeze_counter:
            self.seq = (self.seq + 1) % 256
        reset, self.fault_reset = self.fault_reset, False
        self.vcu.send(SteeringCommand(self.engage, self.target_deg, self.seq, reset))
        self.vcu.send_heartbeat()

    def run(self, seconds: float) -> None:
        self.clock.advance(seconds)

    def status(self) -> VcuStatus:
        st = self.vcu.status()
        assert st is not None
        return st

    def run_until(self, pred, limit_s: float = 2.0, step_s: float = 0.01) -> float:  # type: ignore[no-untyped-def]
        """Advance until ``pred()``; returns the time it took (s)."""
        t0 = self.clock.now_ns
        while not pred():
            if (self.clock.now_ns - t0) / 1e9 > limit_s:
                raise AssertionError("condition not reached in time")
            self.clock.advance(step_s)
        return (self.clock.now_ns - t0) / 1e9


OPEN_RIGS: list[Rig] = []


def close_all() -> None:
    while OPEN_RIGS:
        rig = OPEN_RIGS.pop()
        rig.vcu.close()
        rig.sim.close()


def make_rig(seed: int = 0, m: MachineConfig | None = None) -> Rig:
    m = m or machine(str(TRACTOR))
    from drivers.settings import CanopenVcuSettings

    assert isinstance(m.vcu, CanopenVcuSettings)
    clock = SimClock()
    plant = plant_for(m.vehicle.max_wheel_angle_deg, m.vehicle.max_wheel_rate_deg_s, seed,
                      m.wheel_angle.calibration)
    sim = SimulatedVcu(clock, m.vcu, plant)
    ctx = DriverContext(network_factory=sim.network_factory,
                        extras={"was_calibration": m.wheel_angle.calibration})
    vcu = CanopenVcu(m.vcu, clock, ctx)
    vcu.open()
    rig = Rig(clock, sim, vcu, m)
    clock.every(TICK_S, rig._host_tick, "host", phase_s=0.001)
    OPEN_RIGS.append(rig)
    return rig
