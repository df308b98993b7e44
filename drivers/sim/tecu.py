"""The simulated steer-ready tractor's steering controller, in process: the TECU of
``firmware_bridge/tecu.py`` on a synchronous CAN hub, stepped by the simulated
clock. The world takes it instead of the VCU firmware and valve model."""

from __future__ import annotations

from typing import Any

from drivers.settings import IsobusVcuSettings
from drivers.sim.clock import SimClock
from firmware_bridge import isobus as J
from firmware_bridge.tecu import INNER_LOOP_HZ, SimTecu, TecuParams
from firmware_bridge.transport import FrameHandler, SyncHub, SyncPort

#: a second claimant of the host's address in the fault table: a lower NAME wins
STRANGER_NAME = J.Name(identity_number=1, manufacturer_code=1, function=0x81, device_class=0)


def tecu_params(vehicle: Any) -> TecuParams:
    """The controller's own limits: the tractor's wheel end stops and steering speed
    (a little beyond the machine file's, as the real one is)."""
    return TecuParams(wheelbase_m=vehicle.wheelbase_m,
                      steered_front=vehicle.steered_axle == "front",
                      max_angle_deg=vehicle.max_wheel_angle_deg + 2.0,
                      max_rate_deg_s=vehicle.max_wheel_rate_deg_s * 1.07)


class SimulatedTecu:
    """TECU + wheel on the simulated clock; ``port_factory`` gives host drivers
    their frame port on the same hub. ``angle_deg`` is the true wheel angle."""

    def __init__(self, clock: SimClock, settings: IsobusVcuSettings, params: TecuParams,
                 hub: SyncHub | None = None) -> None:
        self.clock = clock
        self.hub = hub or SyncHub()
        self.port: SyncPort = self.hub.port(self._on_frame)
        self.tecu = SimTecu(self.port.send_frame, params, settings.tecu_address)
        self.tecu.tractor_address = settings.tractor_address
        self.host_address = settings.address
        self.dt_s = 1.0 / INNER_LOOP_HZ
        self.state_log: list[tuple[int, str, str]] = []  # (t_ns, state, exit) on changes
        self.tecu.on_change = self._on_change
        self.tecu.boot(clock.now_ns)
        self.task = clock.every(self.dt_s, self._step, "tecu", phase_s=self.dt_s / 2)
        self._stranger: SyncPort | None = None

    @property
    def angle_deg(self) -> float:
        return self.tecu.angle_deg

    def _on_frame(self, can_id: int, data: bytes, extended: bool) -> None:
        self.tecu.on_frame(can_id, data, extended, self.clock.now_ns)

    def _on_change(self, state: str, exit_code: int) -> None:
        self.state_log.append((self.clock.now_ns, state, str(exit_code)))

    def _step(self, now_ns: int) -> None:
        self.tecu.step(now_ns)

    def set_speed(self, speed_mps: float) -> None:
        self.tecu.speed_mps = speed_mps

    def port_factory(self, handler: FrameHandler) -> SyncPort:
        return self.hub.port(handler)

    def crash(self) -> None:
        """The controller dies: no frames at all; the wheel stays."""
        self.tecu.power_off()
        self.state_log.append((self.clock.now_ns, "OFF", "0"))

    def reboot(self) -> None:
        self.tecu.boot(self.clock.now_ns)
        self.state_log.append((self.clock.now_ns, "BOOT", "0"))

    def _stranger_port(self) -> SyncPort:
        if self._stranger is None:
            self._stranger = self.hub.port(lambda *_: None)
        return self._stranger

    def stranger_claim(self) -> None:
        """A second control function claims this host's address with a lower NAME."""
        self._stranger_port().send_frame(
            J.can_id(J.ADDRESS_CLAIM_PRIORITY, J.PGN_ADDRESS_CLAIMED, self.host_address),
            STRANGER_NAME.to_bytes())

    def impostor_machine_info(self) -> None:
        """A stranger posing as the controller (its address, no claim of its own): the
        controller's machine info with the remote engage switch on."""
        import dataclasses
        mi = dataclasses.replace(self.tecu.machine_info(), engage_switch=J.TwoBit.ON)
        self._stranger_port().send_frame(
            J.can_id(J.GUIDANCE_PRIORITY, J.PGN_GUIDANCE_MACHINE_INFO, self.tecu.address),
            J.encode_machine_info(mi))

    def stranger_frame(self, engage: bool, target_deg: float) -> None:
        """Another guidance system's command to the controller (from address 0x2A)."""
        p = self.tecu.p
        curv = J.curvature_from_wheel_angle(target_deg, p.wheelbase_m, p.steered_front)
        st = J.CommandStatus.INTENDED if engage else J.CommandStatus.NOT_INTENDED
        self._stranger_port().send_frame(
            J.can_id(J.GUIDANCE_PRIORITY, J.PGN_GUIDANCE_SYSTEM_COMMAND, 0x2A,
                     self.tecu.address), J.encode_command(curv, st))

    def close(self) -> None:
        self.task.active = False
        self.hub.close()
