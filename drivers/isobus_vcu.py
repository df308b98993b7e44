"""A steer-ready tractor's steering controller over ISOBUS (``vcu.driver: isobus``).

Behind the same :class:`~drivers.base.SteeringVCU` interface as the CANopen
VCU: the wheel-angle target becomes a curvature in the Guidance System
Command, the Guidance Machine Info becomes the :class:`VcuStatus` the
supervisor already reads. Framing and address claim are done here on
python-can directly (``docs/isobus.md`` says why no J1939 library): every
message is a single 8-byte frame.

* Address claim with the configured NAME at open; a contest from a higher NAME
  is answered with a re-claim, one from a lower NAME loses: "cannot claim"
  and silence (the status then reads OFFLINE: the reaction to a lost VCU).
* :meth:`send` (once per loop tick) and :meth:`repeat_command` (the loop calls
  it between ticks, every ``command_period_s()``) send the command on the
  loop's own clock, never from a timer: a hung loop goes silent and the
  tractor times out (its exit reason 5).
* Frames from a source other than the configured controller or tractor, of a
  wrong length, or standard-identifier frames are rejected and counted.
* The controller's NAME is bound from its Address Claimed (a Request for it is
  sent at open, and every second until answered); its Machine Info is not
  trusted before. Another NAME claiming its address, its "cannot claim", or
  Machine Info clearly faster than its period (two senders) is an integrity
  fault, latched: ``VcuStatus.integrity``, an immediate disable.
* Guidance Machine Info older than ``GUIDANCE_MACHINE_INFO_STALE_S`` reads as
  OFFLINE.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

from drivers.base import SteeringVCU
from drivers.clock import NS_PER_S, Clock
from drivers.errors import DriverConnectError
from drivers.samples import Direction, SteeringCommand, VcuState, VcuStatus
from drivers.settings import IsobusVcuSettings
from firmware_bridge import isobus as J
from firmware_bridge.transport import BusPort, FramePort, open_bus

log = logging.getLogger("rowpilot.isobus")

#: the tractor's speed is extrapolated from its last message to the read with the
#: acceleration between its last two, at most this (a message is up to 100 ms old: an
#: overspeed must not wait for the next one)
MACHINE_SPEED_MAX_ACCEL_MPS2 = 3.0
#: a second command sender for the controller, heard since the last read: foreign
FOREIGN_PGNS = frozenset({J.PGN_GUIDANCE_SYSTEM_COMMAND})
#: Guidance Machine Info closer than this to the one before (s; its period is 100 ms):
#: a second sender posing as the controller (a fault, latched)
MACHINE_INFO_MIN_INTERVAL_S = 0.050
#: while the controller's NAME is not known, a Request for Address Claimed this often (s)
CLAIM_REQUEST_PERIOD_S = 1.0
#: an estimated curvature beyond the machine's wheel lock by more than this (deg) is
#: impossible: the wheel angle is not valid
WHEEL_ANGLE_MARGIN_DEG = 5.0
SPEED_PGNS = frozenset({J.PGN_WHEEL_BASED_SPEED, J.PGN_MACHINE_SELECTED_SPEED})


def name_of(s: IsobusVcuSettings) -> J.Name:
    n = s.name
    return J.Name(identity_number=n.identity_number, manufacturer_code=n.manufacturer_code,
                  function=n.function, device_class=n.device_class,
                  industry_group=n.industry_group, function_instance=n.function_instance,
                  ecu_instance=n.ecu_instance, device_class_instance=n.device_class_instance)


class IsobusVcu(SteeringVCU):
    """The host's side of ISO 11783-7 guidance.

    ``context.extras['vehicle']`` (the machine's vehicle section) gives the geometry
    for the curvature; ``context.extras['isobus_port']`` (optional) builds the frame
    port for a handler (the simulator's synchronous hub).
    """

    settings: IsobusVcuSettings

    def __init__(self, settings: IsobusVcuSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._lock = threading.Lock()
        self.port: FramePort | None = None
        self.claim = J.AddressClaim(name_of(settings), settings.address, self._send_raw)
        self._mi: J.MachineInfo | None = None
        self._mi_ns: int | None = None
        self._mi_seq = 0
        self._speeds: dict[int, tuple[int, J.Speed]] = {}  # pgn -> (t_ns, speed)
        self._prev_speeds: dict[int, tuple[int, J.Speed]] = {}  # the one before
        self._foreign = 0
        self._last_cmd: bytes | None = None
        self._last_seq = 0
        self._last_cmd_ns: int | None = None
        self._echo: int | None = None  # the seq of the last command the controller had
        self._intended = False
        self._tecu_name: int | None = None  # the controller's NAME, from its claim
        self._last_mi_rx_ns: int | None = None
        #: faults of the bus's integrity (code -> message), latched until reopened
        self._integrity: dict[str, str] = {}
        self._request_ns: int | None = None
        extras = getattr(context, "extras", None) or {}
        vehicle = extras.get("vehicle")
        if vehicle is None:
            raise DriverConnectError("vcu: the isobus driver needs the machine's vehicle "
                                     "geometry (context.extras['vehicle'])")
        self.wheelbase_m = float(vehicle.wheelbase_m)
        self.steered_front = vehicle.steered_axle == "front"
        self.max_wheel_angle_deg = float(getattr(vehicle, "max_wheel_angle_deg", 90.0))
        self._port_factory = extras.get("isobus_port")

    # ----------------------------------------------------------------- bring-up

    def _open(self) -> None:
        b = self.settings.bus
        if self._port_factory is not None:
            self.port = self._port_factory(self._on_frame)
        else:
            try:
                bus = open_bus(b.interface, b.channel, b.bitrate)
            except Exception as exc:
                raise DriverConnectError(f"vcu: cannot open CAN {b.interface}:{b.channel}: "
                                         f"{exc}") from exc
            self.port = BusPort(bus, self._on_frame)
        with self._lock:
            self._tecu_name, self._integrity, self._last_mi_rx_ns = None, {}, None
        now = self.clock.monotonic_ns()
        self.claim.start(now)
        self._request_claims(now)

    def _request_claims(self, now: int) -> None:
        """A Request for Address Claimed (global): the controller answers with its NAME,
        which this host binds (a controller that claimed before this host started)."""
        self._request_ns = now
        self._send_raw(J.can_id(J.ADDRESS_CLAIM_PRIORITY, J.PGN_REQUEST, self.settings.address,
                                J.GLOBAL_ADDRESS),
                       J.PGN_ADDRESS_CLAIMED.to_bytes(3, "little"))

    def _fault(self, code: str, message: str) -> None:
        """A latched integrity fault (call with the lock held)."""
        if code not in self._integrity:
            log.error("isobus: %s: %s", code, message)
            self._integrity[code] = message
        self.counters[f"integrity:{code}"] += 1

    def _close(self) -> None:
        port, self.port = self.port, None
        if port is not None:
            port.close()

    def _send_raw(self, can_id: int, data: bytes) -> None:
        port = self.port
        if port is not None:
            port.send_frame(can_id, data)

    # ----------------------------------------------------------------- frames in

    def _on_frame(self, can_id: int, data: bytes, extended: bool) -> None:
        """Every frame heard (the receive thread, or the hub's pump)."""
        if not extended:
            # CANopen and other 11-bit traffic share some buses: not ours
            self.counters["rejected:standard_id"] += 1
            return
        fid = J.parse_id(can_id)
        now = self.clock.monotonic_ns()
        s = self.settings
        try:
            if fid.pgn == J.PGN_ADDRESS_CLAIMED:
                with self._lock:
                    self._on_claim(fid.source, J.name_value(data))
                    self.claim.on_claim(fid.source, data)
            elif fid.pgn == J.PGN_REQUEST:
                pgn = J.request_pgn(data)
                if pgn is None:
                    self.counters["rejected:garbled"] += 1
                    return
                with self._lock:
                    self.claim.on_request(pgn, fid.destination)
            elif fid.pgn == J.PGN_GUIDANCE_MACHINE_INFO:
                if fid.source != s.tecu_address:
                    self.counters["rejected:foreign_source"] += 1
                    return
                if fid.destination not in (J.GLOBAL_ADDRESS, s.address):
                    return
                mi = J.decode_machine_info(data)
                with self._lock:
                    if self._tecu_name is None:
                        # before the controller's claim: anyone's (not trusted)
                        self.counters["rejected:unclaimed"] += 1
                        return
                    last, self._last_mi_rx_ns = self._last_mi_rx_ns, now
                    if last is not None and \
                            now - last < MACHINE_INFO_MIN_INTERVAL_S * NS_PER_S:
                        self._fault("tecu_two_senders",
                                    f"machine info {(now - last) / 1e6:.0f} ms after the last "
                                    f"(period {J.GUIDANCE_PERIOD_S * 1000:.0f} ms): a second "
                                    f"sender at 0x{s.tecu_address:02X}")
                    self._mi, self._mi_ns = mi, now
                    self._mi_seq += 1
                    if self._last_cmd_ns is not None:
                        self._echo = self._last_seq
            elif fid.pgn in SPEED_PGNS:
                if fid.source != s.tractor_address:
                    self.counters["rejected:foreign_source"] += 1
                    return
                sp = J.decode_speed(data)
                with self._lock:
                    if fid.pgn in self._speeds:
                        self._prev_speeds[fid.pgn] = self._speeds[fid.pgn]
                    self._speeds[fid.pgn] = (now, sp)
            elif fid.pgn in FOREIGN_PGNS and fid.destination in (J.GLOBAL_ADDRESS,
                                                                 s.tecu_address):
                with self._lock:
                    self._foreign += 1  # someone else commands the controller
                self.counters["foreign_commands"] += 1
        except ValueError:
            self.counters["rejected:garbled"] += 1

    def _on_claim(self, source: int, name: int) -> None:
        """Address Claimed heard (lock held): the controller's NAME bound from its first
        claim; another NAME at its address, or its "cannot claim", is a fault. A lower
        NAME taking this host's own address is named too (the claim then loses)."""
        s = self.settings
        if source == s.tecu_address:
            if self._tecu_name is None:
                self._tecu_name = name
                self.counters["tecu_name_bound"] += 1
            elif name != self._tecu_name:
                self._fault("tecu_name_conflict",
                            f"NAME 0x{name:016X} claims the steering controller's address "
                            f"0x{source:02X} (bound to 0x{self._tecu_name:016X})")
        elif source == J.NULL_ADDRESS and self._tecu_name is not None \
                and name == self._tecu_name:
            self._fault("tecu_claim_lost", "the steering controller cannot claim its address")
        if source == s.address and name != self.claim.name.value() \
                and name < self.claim.name.value():
            self._fault("isobus_address_lost",
                        f"NAME 0x{name:016X} (lower) claims this host's address "
                        f"0x{source:02X}: this host falls silent")

    # ----------------------------------------------------------------- the loop

    def curvature_km(self, angle_deg: float) -> float:
        """The ISOBUS curvature (km^-1, right positive) for a wheel angle (deg, left +)."""
        return J.curvature_from_wheel_angle(angle_deg, self.wheelbase_m, self.steered_front)

    def command_period_s(self) -> float | None:
        return J.GUIDANCE_PERIOD_S

    def _send(self, cmd: SteeringCommand) -> None:
        status = J.CommandStatus.INTENDED if cmd.engage else J.CommandStatus.NOT_INTENDED
        data = J.encode_command(self.curvature_km(cmd.target_angle_deg), status)
        with self._lock:
            self._last_cmd, self._last_seq = data, cmd.seq
            self._intended = cmd.engage
        self._transmit(data)

    def _transmit(self, data: bytes) -> None:
        now = self.clock.monotonic_ns()
        with self._lock:
            may = self.claim.may_send(now)
        if not may:
            self.counters["held_for_claim"] += 1
            return
        with self._lock:
            self._last_cmd_ns = now
        self._send_raw(J.can_id(J.GUIDANCE_PRIORITY, J.PGN_GUIDANCE_SYSTEM_COMMAND,
                                self.settings.address, self.settings.tecu_address), data)

    def repeat_command(self) -> None:
        """The last command again (the loop calls this between its ticks)."""
        with self._lock:
            data = self._last_cmd
        if data is not None:
            self._guard("repeat", lambda: self._transmit(data))

    def last_command_ns(self) -> int | None:
        with self._lock:
            return self._last_cmd_ns

    def _send_heartbeat(self) -> None:
        pass  # the command itself, every 100 ms, is the controller's sign of life

    def was_valid(self) -> bool:
        """The estimated curvature is fresh and available."""
        with self._lock:
            mi, t = self._mi, self._mi_ns
        if mi is None or t is None or mi.curvature_km is None \
                or self.clock.monotonic_ns() - t > J.GUIDANCE_MACHINE_INFO_STALE_S * NS_PER_S:
            return False
        angle = J.wheel_angle_from_curvature(mi.curvature_km, self.wheelbase_m,
                                             self.steered_front)
        return abs(angle) <= self.max_wheel_angle_deg + WHEEL_ANGLE_MARGIN_DEG

    def _speed(self, now: int) -> tuple[float | None, Direction]:
        """The tractor's speed (negative reversing) and direction, from machine
        selected speed, else wheel-based speed, when fresh."""
        if self.settings.speed_source != "machine":
            return None, Direction.UNKNOWN
        with self._lock:
            speeds, prevs = dict(self._speeds), dict(self._prev_speeds)
        for pgn in (J.PGN_MACHINE_SELECTED_SPEED, J.PGN_WHEEL_BASED_SPEED):
            got = speeds.get(pgn)
            if got is None or now - got[0] > self.settings.speed_max_age_s * NS_PER_S:
                continue
            v = _signed(got[1])
            if v is None:
                continue  # no speed, or a speed without a direction: the next source
            prev = prevs.get(pgn)
            v_prev = None if prev is None else _signed(prev[1])
            if prev is not None and v_prev is not None and got[0] > prev[0]:
                a = (v - v_prev) / ((got[0] - prev[0]) / NS_PER_S)
                a = max(-MACHINE_SPEED_MAX_ACCEL_MPS2, min(MACHINE_SPEED_MAX_ACCEL_MPS2, a))
                ahead = v + a * (now - got[0]) / NS_PER_S
                v = ahead if (ahead < 0) == (v < 0) else 0.0  # never reversed by it
            return v, Direction.REVERSE if got[1].direction is J.Direction.REVERSE \
                else Direction.FORWARD
        return None, Direction.UNKNOWN

    def _status(self) -> VcuStatus | None:
        now = self.clock.monotonic_ns()
        with self._lock:
            mi, t, seq, echo = self._mi, self._mi_ns, self._mi_seq, self._echo
            foreign, self._foreign = self._foreign, 0
            intended = self._intended
            lost = self.claim.state is J.ClaimState.LOST
            unbound = self._tecu_name is None
            integrity = tuple(self._integrity.items())
        if unbound and (self._request_ns is None
                        or now - self._request_ns >= CLAIM_REQUEST_PERIOD_S * NS_PER_S):
            self._request_claims(now)
        if mi is None or t is None:
            return None
        age = (now - t) / NS_PER_S
        exit_row = J.exit_reason(mi.exit_code)
        if lost or age > J.GUIDANCE_MACHINE_INFO_STALE_S:
            state = VcuState.OFFLINE
        elif J.TwoBit.ERROR in (mi.readiness, mi.lockout):
            state = VcuState.FAULT
        elif mi.readiness is not J.TwoBit.ON or mi.lockout is not J.TwoBit.OFF:
            state = VcuState.NOT_READY
        elif intended and exit_row is None and mi.reset_request is not J.TwoBit.ON:
            # (a controller asking for the reset is not steering: rebooted, or exited)
            state = VcuState.ENGAGED
        else:
            state = VcuState.READY
        if lost:
            self.counters["address_lost"] += 1
        curv = mi.curvature_km
        angle = (0.0 if curv is None else
                 J.wheel_angle_from_curvature(curv, self.wheelbase_m, self.steered_front))
        speed, direction = self._speed(now)
        switch = {J.TwoBit.ON: True, J.TwoBit.OFF: False}.get(mi.engage_switch)
        return VcuStatus(
            t_rx_ns=t, seq=seq, state=state, actual_angle_deg=angle, was_raw_counts=0,
            pwm_duty_pct=0.0, fault_code=mi.exit_code, heartbeat_age_s=age,
            valve_ready=mi.readiness is J.TwoBit.ON, override=mi.exit_code == 3,
            engage_switch=switch, echo_seq=echo,
            host_alive=mi.exit_code != 5, direction=direction, foreign_commands=foreign,
            exit_code=mi.exit_code, limit_status=mi.limit, machine_speed_mps=speed,
            integrity=integrity)


def _signed(sp: J.Speed) -> float | None:
    """A speed message's speed, negative reversing; None without speed or direction."""
    if sp.speed_mps is None or not math.isfinite(sp.speed_mps):
        return None
    if sp.direction is J.Direction.FORWARD:
        return sp.speed_mps
    if sp.direction is J.Direction.REVERSE:
        return -sp.speed_mps
    return None
