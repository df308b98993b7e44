"""The simulated VCU on the simulated steering: the contract's firmware, in
process, on a synchronous CAN hub, stepped by the simulated clock."""

from __future__ import annotations

from typing import Any

from drivers.settings import CanBus, CanopenVcuSettings, WasCalibration
from drivers.sim.clock import SimClock
from drivers.sim.plant import PlantParams, SteeringPlant
from firmware_bridge import contract as C
from firmware_bridge.firmware import INNER_LOOP_HZ, VcuFirmware
from firmware_bridge.transport import SyncHub, SyncNetwork


class SimulatedVcu:
    """Firmware + plant; ``network_factory`` gives host drivers their network."""

    def __init__(self, clock: SimClock, settings: CanopenVcuSettings, plant: SteeringPlant,
                 hub: SyncHub | None = None) -> None:
        self.clock = clock
        self.hub = hub or SyncHub()
        self.plant = plant
        self.firmware = VcuFirmware(self.hub.network(), plant, clock, settings.node_id)
        self.dt_s = 1.0 / INNER_LOOP_HZ
        self.task = clock.every(self.dt_s, self._step, "vcu", phase_s=self.dt_s / 2)
        self.state_log: list[tuple[int, str, str]] = []  # (t_ns, state, fault) on changes
        self._last_state = self.firmware.state
        self._stranger: SyncNetwork | None = None

    def _step(self, now_ns: int) -> None:
        self.plant.advance(self.dt_s)
        self.firmware.step()
        fw = self.firmware
        if fw.state is not self._last_state:
            self._last_state = fw.state
            self.state_log.append((now_ns, fw.state.name, fw.last_fault.name))

    def network_factory(self, bus: CanBus) -> SyncNetwork:
        return self.hub.network()

    def crash(self) -> None:
        """The VCU dies: no frames at all (valve neutral)."""
        self.firmware.power_off()
        for net in self.hub.networks:
            if net is self.firmware.network:
                net.alive = False

    def stranger_frame(self, engage: bool, target_deg: float) -> None:
        """Another node's command on the VCU's RPDO, the worst one it can send: the
        next counter after the one the VCU last accepted, so the +1 rule takes it."""
        fw = self.firmware
        seq = 0 if fw.last_seq is None else (fw.last_seq + 1) % 256
        data = C.RPDO1.pack(round(target_deg * C.CENTI), C.control_word(engage, seq))
        if self._stranger is None:
            self._stranger = self.hub.network()
        self._stranger.send_message(C.RPDO1_BASE + fw.node_id, data)

    def reboot(self) -> None:
        self.firmware.boot()

    def close(self) -> None:
        self.task.active = False
        self.hub.close()


SENSOR_OFFSET_COUNTS = 2.0  # the real potentiometer sits this far from its calibration
SENSOR_GAIN_ERROR = 0.01  # and its gain differs by this share


def plant_for(max_angle_deg: float, max_rate_deg_s: float, seed: int,
              was: WasCalibration | None = None, **over: Any) -> SteeringPlant:
    """A plant whose end stops and speed match the machine file, and whose
    potentiometer matches the machine's WAS calibration up to a small offset and
    gain error (as after a calibration on the vehicle)."""
    sensor: dict[str, float] = {}
    if was is not None:
        sensor = {"counts_per_deg": was.counts_per_deg * (1 + SENSOR_GAIN_ERROR),
                  "zero_counts": was.zero_counts + SENSOR_OFFSET_COUNTS}
    p = PlantParams(max_angle_deg=max_angle_deg + 2.0, max_rate_deg_s=max_rate_deg_s * 1.07,
                    **{**sensor, **over})
    return SteeringPlant(p, seed)
