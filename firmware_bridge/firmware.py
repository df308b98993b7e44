"""A simulated steering VCU firmware that implements the contract.

It runs on canopen's ``LocalNode`` and adds what that class lacks: the RPDO's
data is decoded and copied into the object dictionary by this firmware (the
library does not), and the host heartbeat is consumed here (the library has
no consumer). Heartbeats and status PDOs are sent from the firmware's own
loop, never from a timer thread, so a hung loop goes silent as real firmware
would.

The inner loop, run at ``INNER_LOOP_HZ`` by :meth:`VcuFirmware.step`, closes
the wheel-angle loop: a rate-limited target, P + I on the angle error, a
minimum duty that breaks the valve's deadband, a duty ceiling; and supervises
the host (heartbeat consumer, command timeout, sequence counter +1), the
wheel-angle sensor (range, stuck while driven, impossible rate) and the
operator (steering-wheel torque, or the wheel leaving the target).

The rules against the host (docs/vcu-contract.md): a command is valid only
with its counter +1 (or the first since boot); engage and fault reset act
only on a rising edge between two consecutive valid commands; a disengage is
always accepted; FAULT is left only by a fault reset, to READY, and survives
NMT changes; only a one-byte operational heartbeat is a live host; while
engaged no SDO write may change supervision or communication.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import canopen
from canopen import SdoAbortedError
from canopen.nmt import NMT_STATES

from drivers.clock import NS_PER_S, Clock
from firmware_bridge import contract as C

log = logging.getLogger("rowpilot.vcu_firmware")

INNER_LOOP_HZ = C.INNER_LOOP_HZ
SDO_VALUE_TOO_HIGH = 0x06090031
SDO_VALUE_TOO_LOW = 0x06090032
SDO_VALUE_RANGE = 0x06090030  # value range of parameter exceeded (a wrong host node id)
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82
SDO_READ_ONLY = 0x06010002  # attempt to write a read only object (a static PDO's layout)
SDO_STATE_REFUSED = 0x08000022  # data cannot be stored in the present device state
STUCK_MIN_COUNTS = 2  # a driven wheel must move the sensor at least this much
STUCK_DRIVE_FACTOR = 2.0  # "driving hard": this many times the minimum duty
STUCK_TRAVEL_DEG = 0.3  # the valve model says the wheel moved this far: the sensor must show it
OVERRIDE_HOLD_S = 1.0  # the override bit stays set this long after the operator lets go
RATE_NOISE_DEG_S = 20.0  # sensor noise between two samples, allowed above the steering's rate
OVERRIDE_MIN_RATE_DEG_S = 2.0  # a wheel turning against the valve faster than this: the operator
RATE_FILTER = 0.3  # first-order filter on the wheel's angular rate
MIN_STEP_DT_S = 1e-4  # a step's time step is at least this (two steps at one instant)


class SteeringIO(Protocol):
    """What the firmware reads and drives (the simulated steering, or hardware)."""

    def was_counts(self) -> int: ...

    def steering_torque_nm(self) -> float: ...

    def set_pwm(self, duty_pct: float) -> None: ...

    def engage_switch(self) -> bool: ...

    def direction_input(self) -> int:
        """The direction selector as :class:`contract.Input` bits."""
        ...


#: the contract's bits as ints, once (the inner loop builds its words from them)
_VALVE_READY = int(C.StatusBit.VALVE_READY)
_OVERRIDE = int(C.StatusBit.OVERRIDE)
_ENGAGE_SWITCH = int(C.StatusBit.ENGAGE_SWITCH)
_HOST_ALIVE = int(C.StatusBit.HOST_ALIVE)
_WAS_VALID = int(C.StatusBit.WAS_VALID)
_CONFIGURED = int(C.StatusBit.CONFIGURED)
_FORWARD = int(C.Input.FORWARD)
_DIRECTION_MASK = int(C.Input.FORWARD | C.Input.REVERSE)
_HEARTBEAT_CODES = {"OPERATIONAL": C.NMT_OPERATIONAL, "STOPPED": C.NMT_STOPPED}
#: canopen's NMT state codes by name: the loop compares the node's code (``nmt.state``
#: is a property that looks the name up, three times a step), the same test
_NMT_CODE = {name: code for code, name in NMT_STATES.items()}
_NMT_INITIALISING, _NMT_OPERATIONAL = _NMT_CODE["INITIALISING"], _NMT_CODE["OPERATIONAL"]
#: the heartbeat's one byte by NMT state code, made once (the loop sends it every 20 ms)
_HEARTBEAT_FRAMES = {_NMT_CODE[k]: bytes([v]) for k, v in _HEARTBEAT_CODES.items()}
_HEARTBEAT_PREOPERATIONAL = bytes([C.NMT_PREOPERATIONAL])
_HOST_OPERATIONAL = bytes([C.NMT_OPERATIONAL])  # the only live host's heartbeat
_CONFIGURED_ALL = frozenset({0x2200, 0x2300, 0x2400})  # the objects the host must write
#: the states, for the loop's tests (a module lookup, not two)
_BOOT, _READY, _ENGAGED, _FAULT = C.State.BOOT, C.State.READY, C.State.ENGAGED, C.State.FAULT
_TPDO1_PACK, _TPDO2_PACK = C.TPDO1.pack, C.TPDO2.pack
_CENTI = C.CENTI
_MIN_RATE_DT_S = 1.0 / INNER_LOOP_HZ  # a rate is taken over at least one nominal period
_copysign = math.copysign  # (looked up once: the loop calls it every step)

#: the PDOs' COB-IDs, transmission types and mappings (index: subindices; None: all):
#: the VCU sends and reads its PDOs as the contract fixes them (C.RPDO1, C.TPDO1,
#: C.TPDO2 on the contract's COB-IDs), so another value is refused, not stored and ignored
STATIC_PDO_SUBS: dict[int, frozenset[int] | None] = {
    0x1400: frozenset({1, 2}), 0x1600: None, 0x1800: frozenset({1, 2, 3}),
    0x1801: frozenset({1, 2, 3}), 0x1A00: None, 0x1A01: None}

#: objects no SDO may change while ENGAGED (supervision and communication)
GUARDED_WHILE_ENGAGED = (frozenset({0x1016, 0x1017, 0x2200, 0x2300, 0x2400, 0x2500, 0x2600})
                         | frozenset(range(0x1400, 0x1A02)))


@dataclass
class Params:
    """Contract parameters in engineering units. The defaults here are the contract's
    (the EDS defaults, ``contract.py``); the firmware boots from the EDS."""

    max_angle_deg: float = 35.0
    max_rate_deg_s: float = 30.0
    kp: float = 8.0
    ki: float = 2.0
    min_pwm: float = 12.0
    max_pwm: float = 80.0
    deadband_deg: float = 0.2
    counts_per_deg: float = 20.0
    zero_counts: float = 2048.0
    ackermann: float = 0.0
    min_counts: int = 1150
    max_counts: int = 2950
    cmd_timeout_s: float = 0.3
    override_torque_nm: float = 3.0
    override_tol_deg: float = 3.0
    override_time_s: float = 0.03
    stuck_time_s: float = 0.08
    rate_margin: float = 1.5
    host_timeout_s: float = 0.3
    heartbeat_period_s: float = 0.02
    status_period_s: float = 0.02
    valve_dead_time_s: float = 0.05
    test_limit_deg: float = 15.0
    test_stuck_pwm: float = 50.0


def _defaults_from_od(od: canopen.ObjectDictionary) -> Params:
    def d(index: int, sub: int) -> int:
        o: Any = od[index]
        v = (o[sub] if sub else o).default
        return int(v)

    return Params(
        max_angle_deg=d(0x2200, 1) / C.CENTI, max_rate_deg_s=d(0x2200, 2) / C.CENTI,
        kp=d(0x2300, 1) / C.CENTI, ki=d(0x2300, 2) / C.CENTI, min_pwm=d(0x2300, 3) / C.CENTI,
        max_pwm=d(0x2300, 4) / C.CENTI, deadband_deg=d(0x2300, 5) / C.CENTI,
        counts_per_deg=d(0x2400, 1) / C.MILLI, zero_counts=d(0x2400, 2) / C.CENTI,
        ackermann=d(0x2400, 3) / C.ACKERMANN_SCALE, min_counts=d(0x2400, 4),
        max_counts=d(0x2400, 5), cmd_timeout_s=d(0x2500, 1) / C.MILLI,
        override_torque_nm=d(0x2500, 2) / C.CENTI, override_tol_deg=d(0x2500, 3) / C.CENTI,
        override_time_s=d(0x2500, 4) / C.MILLI, stuck_time_s=d(0x2500, 5) / C.MILLI,
        rate_margin=d(0x2500, 6) / 100.0, valve_dead_time_s=d(0x2500, 7) / C.MILLI,
        host_timeout_s=(d(0x1016, 1) & 0xFFFF) / C.MILLI,
        heartbeat_period_s=d(0x1017, 0) / C.MILLI, status_period_s=d(0x1800, 5) / C.MILLI,
        test_limit_deg=d(0x2600, 1) / C.CENTI, test_stuck_pwm=d(0x2600, 2) / C.CENTI,
    )


def _i16(v: float) -> int:
    """``v`` rounded, clamped to a signed 16-bit field."""
    r = round(v)
    return -32768 if r < -32768 else 32767 if r > 32767 else r


def counts_to_angle(counts: float, p: Params) -> float:
    """Potentiometer counts to wheel angle (deg, left positive), with the
    quadratic Ackermann correction ``angle = lin + k * lin * |lin|``."""
    lin = (counts - p.zero_counts) / p.counts_per_deg
    return lin + p.ackermann * lin * abs(lin)


class VcuFirmware:
    """The VCU on a canopen network; call :meth:`step` at ``INNER_LOOP_HZ``."""

    def __init__(self, network: canopen.Network, io: SteeringIO, clock: Clock,
                 node_id: int = C.DEFAULT_NODE_ID) -> None:
        self.network = network
        self.io = io
        self.clock = clock
        self.node_id = node_id
        self.lock = threading.RLock()
        self.node = canopen.LocalNode(node_id, C.load_od(node_id))
        self._nmt = self.node.nmt  # (the loop reads its state code every step)
        self.defaults = _defaults_from_od(self.node.object_dictionary)
        # the library would start a timer thread for the heartbeat: we send it ourselves
        self.node.nmt.start_heartbeat = self._set_heartbeat_period  # type: ignore[method-assign,assignment]
        self.node.nmt.stop_heartbeat = lambda: None  # type: ignore[method-assign]
        network.add_node(self.node)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.node.rpdo.read(from_od=True)
        self.node.rpdo[1].add_callback(self._on_command)
        self.node.tpdo.read(from_od=True)
        network.subscribe(C.HEARTBEAT_BASE + C.HOST_NODE_ID, self._on_host_heartbeat)
        network.subscribe(0x000, self._on_nmt)  # which reset it is (canopen does not say)
        self.emcy_sent: list[int] = []
        #: frames the firmware refused, by reason (kept across boots)
        self.rejected: collections.Counter[str] = collections.Counter()
        self.on_emcy: Callable[[int], None] | None = None
        self.powered = True
        self.boot()

    # ----------------------------------------------------------------- life cycle

    def boot(self, keep_fault: bool = False) -> None:
        """Power-on or reset: defaults, BOOT, boot-up message, pre-operational.

        :param keep_fault: an NMT reset communication: a latched FAULT stays latched
            (only a power cycle or a reset node clears it; any node may send NMT).
        """
        with self.lock:
            latched = (keep_fault and getattr(self, "state", None) is C.State.FAULT)
            fault = getattr(self, "fault", C.Fault.NONE)
            self.p = Params(**vars(self.defaults))
            self.node.data_store.clear()
            self.configured: set[int] = set()
            self.state = C.State.FAULT if latched else C.State.BOOT
            self.fault = fault if latched else C.Fault.NONE
            self.last_fault = self.fault
            self.last_frame_ns: int | None = None  # any command frame, valid or not
            self.nmt_reset_command = 0
            self.target_deg = 0.0
            self.target_rl_deg = 0.0
            self.engage_req = False
            # valve test (open loop): asked by the last valid command, the mode of the
            # present engagement, and the duty the host commands (%)
            self.test_req = False
            self.valve_test = False
            self.test_duty = 0.0
            # the engage and fault reset bits of the previous valid command; None: no valid
            # command since boot or since the sequence broke (an edge needs two valid ones)
            self.prev_engage_req: bool | None = None
            self.prev_fault_reset: bool | None = None
            self.rising_edge = False
            self.reset_edge = False
            self.last_seq: int | None = None  # of the last frame, valid or resynchronising
            self.accepted_seq: int | None = None  # of the last valid command (status echo)
            self.last_valid_cmd_ns: int | None = None
            self.last_host_hb_ns: int | None = None
            self.angle_deg = 0.0
            self.angle_rate = 0.0
            self.counts = 0
            self.prev_counts: int | None = None
            self.prev_angle: float | None = None
            self.was_valid = False
            self.integrator = 0.0
            self.pwm = 0.0
            self.override = False
            self.override_since_ns: int | None = None
            self.override_until_ns = 0
            self.angle_dev_since_ns: int | None = None
            self.stuck_drive_s = 0.0
            self.stuck_ref_counts = 0
            self.stuck_travel_deg = 0.0
            self.pwm_history: collections.deque[float] = self._stuck_window()
            self.out_of_limits = False
            self.torque_nm = 0.0
            now = self.clock.monotonic_ns()
            self.last_step_ns = now
            self.next_hb_ns = now
            self.next_tpdo_ns = now
            self.io.set_pwm(0.0)
            self.network.send_message(C.HEARTBEAT_BASE + self.node_id, bytes([C.NMT_BOOTUP]))
            self.node.nmt.state = "PRE-OPERATIONAL"

    def power_off(self) -> None:
        """Stop everything: no frames, valve neutral (a crash or unplugging)."""
        with self.lock:
            self.powered = False
            self.io.set_pwm(0.0)

    def _set_heartbeat_period(self, period_ms: int) -> None:
        # the library calls this from its own 0x1017 write handler, which runs before
        # ours: while ENGAGED ours refuses every 0x1017 write, so nothing may change here
        if self.state is not C.State.ENGAGED:
            self.p.heartbeat_period_s = period_ms / C.MILLI

    # ----------------------------------------------------------------- SDO

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        with self.lock:
            if od.min is not None and isinstance(value, int) and value < od.min:
                raise SdoAbortedError(SDO_VALUE_TOO_LOW)
            if od.max is not None and isinstance(value, int) and value > od.max:
                raise SdoAbortedError(SDO_VALUE_TOO_HIGH)
            if index in GUARDED_WHILE_ENGAGED and self.state is C.State.ENGAGED:
                self.rejected["sdo_while_engaged"] += 1
                raise SdoAbortedError(SDO_STATE_REFUSED)
            if index in GUARDED_WHILE_ENGAGED and self.node.nmt.state == "OPERATIONAL":
                # parameters change only in a configuration phase (pre-operational: the
                # VCU is in BOOT and the host sees it), never behind an operational host
                self.rejected["sdo_while_operational"] += 1
                raise SdoAbortedError(SDO_STATE_REFUSED)
            if index in STATIC_PDO_SUBS and value != od.default:
                subs = STATIC_PDO_SUBS[index]
                if subs is None or subindex in subs:
                    self.rejected["sdo_static_pdo"] += 1
                    raise SdoAbortedError(SDO_READ_ONLY)
            if (index, subindex) == (0x1016, 1):
                self._check_consumer_heartbeat(int(value))
            p = self.p
            scale = {
                (0x2200, 1): ("max_angle_deg", C.CENTI), (0x2200, 2): ("max_rate_deg_s", C.CENTI),
                (0x2300, 1): ("kp", C.CENTI), (0x2300, 2): ("ki", C.CENTI),
                (0x2300, 3): ("min_pwm", C.CENTI), (0x2300, 4): ("max_pwm", C.CENTI),
                (0x2300, 5): ("deadband_deg", C.CENTI),
                (0x2400, 1): ("counts_per_deg", C.MILLI), (0x2400, 2): ("zero_counts", C.CENTI),
                (0x2400, 3): ("ackermann", C.ACKERMANN_SCALE),
                (0x2500, 1): ("cmd_timeout_s", C.MILLI),
                (0x2500, 2): ("override_torque_nm", C.CENTI),
                (0x2500, 3): ("override_tol_deg", C.CENTI),
                (0x2500, 4): ("override_time_s", C.MILLI), (0x2500, 5): ("stuck_time_s", C.MILLI),
                (0x2500, 6): ("rate_margin", 100.0), (0x1800, 5): ("status_period_s", C.MILLI),
                (0x2500, 7): ("valve_dead_time_s", C.MILLI),
                (0x2600, 1): ("test_limit_deg", C.CENTI), (0x2600, 2): ("test_stuck_pwm", C.CENTI),
            }
            if (index, subindex) == (0x2400, 1) and value == 0:
                raise SdoAbortedError(SDO_VALUE_TOO_LOW)
            if (index, subindex) in scale:
                name, div = scale[(index, subindex)]
                setattr(p, name, value / div)
            elif (index, subindex) == (0x2400, 4):
                p.min_counts = int(value)
            elif (index, subindex) == (0x2400, 5):
                p.max_counts = int(value)
            elif (index, subindex) == (0x1016, 1):
                p.host_timeout_s = (int(value) & 0xFFFF) / C.MILLI
            if (index, subindex) == (0x2500, 7):
                self.pwm_history = self._stuck_window()
            if index in (0x2200, 0x2300, 0x2400):
                self.configured.add(index)

    def _stuck_window(self) -> collections.deque[float]:
        """The duties of the valve's dead time (0x2500:7), neutral."""
        return collections.deque([0.0] * max(1, round(self.p.valve_dead_time_s
                                                      * INNER_LOOP_HZ)))

    def _check_consumer_heartbeat(self, value: int) -> None:
        """0x1016:1 is this host only, with a timeout within the contract's bounds."""
        node, ms = value >> 16, value & 0xFFFF
        if node != C.HOST_NODE_ID:
            self.rejected["sdo_consumer_node"] += 1
            raise SdoAbortedError(SDO_VALUE_RANGE)
        if ms < C.HOST_TIMEOUT_MIN_MS:
            self.rejected["sdo_consumer_timeout"] += 1
            raise SdoAbortedError(SDO_VALUE_TOO_LOW)
        if ms > C.HOST_TIMEOUT_MAX_MS:
            self.rejected["sdo_consumer_timeout"] += 1
            raise SdoAbortedError(SDO_VALUE_TOO_HIGH)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        live = {0x2100: self._status_word, 0x2101: lambda: round(self.angle_deg * C.CENTI),
                0x2102: lambda: self.counts, 0x2103: lambda: round(self.pwm * C.CENTI),
                0x2104: lambda: int(self.last_fault), 0x1001: self._error_register,
                0x2105: lambda: round(self.torque_nm * C.CENTI), 0x2106: self._cmd_age_ms,
                0x2107: self._digital_inputs}
        fn = live.get(index)
        return fn() if fn is not None else None

    # ----------------------------------------------------------------- frames in

    def _on_command(self, pdo: Any) -> None:
        """RPDO1: copy into the dictionary (LocalNode does not) and check it."""
        if not self.powered:
            return
        data = bytes(pdo.data)
        if len(data) != C.RPDO1.size:
            self.rejected["rpdo_length"] += 1
            return  # a stranger's frame on our COB-ID: not a command
        with self.lock:
            raw_target, word = C.RPDO1.unpack(data)
            self.node.data_store.setdefault(0x2000, {})[0] = data[0:2]
            self.node.data_store.setdefault(0x2001, {})[0] = data[2:4]
            if self.node.nmt.state != "OPERATIONAL":
                self.rejected["rpdo_not_operational"] += 1
                return
            engage, seq, fault_reset = C.decode_control(word)
            now = self.clock.monotonic_ns()
            plus_one = self.last_seq is None or seq == (self.last_seq + 1) % 256
            # a counter that breaks the chain while frames keep coming: two nodes command
            # this VCU (a stranger, or a second host). Only after a silence of the command
            # timeout may a new sender (a restarted host) start a chain of its own.
            talking = (self.last_frame_ns is not None
                       and now - self.last_frame_ns <= self.p.cmd_timeout_s * NS_PER_S)
            self.last_frame_ns = now
            self.last_seq = seq  # a valid frame, or a resynchronisation
            if not engage:
                self._disengage()  # always accepted, whatever the counter
            if not plus_one:
                self.rejected["sequence"] += 1
                self._break_sequence()
                if talking and self.state is not _FAULT:
                    self._enter_fault(C.Fault.SEQUENCE_ERROR)
                return
            test = C.is_valve_test(word)
            target = raw_target / C.CENTI  # deg, or in a valve test the duty in %
            limit = self.p.max_pwm if test else self.p.max_angle_deg
            if abs(target) > limit + 1e-9:
                self.rejected["out_of_limits"] += 1
                self._break_sequence()
                if not self.out_of_limits:
                    self._emcy(C.Fault.COMMAND_OUT_OF_LIMITS)
                self.out_of_limits = True
                return
            self.out_of_limits = False
            self.last_valid_cmd_ns = self.clock.monotonic_ns()
            self.accepted_seq = seq
            self.test_req = test
            if test:
                self.test_duty = target
            else:
                self.target_deg = target
            if self.state is _ENGAGED and test is not self.valve_test:
                self._disengage()  # a test never turns into steering, nor back
            if engage and self.prev_engage_req is False:
                self.rising_edge = True
            if fault_reset and self.prev_fault_reset is False:
                self.reset_edge = True
            self.prev_engage_req = engage
            self.prev_fault_reset = fault_reset
            self.engage_req = engage

    def _disengage(self) -> None:
        """A command with the engage bit clear: out of ENGAGED at once, request dropped."""
        self.engage_req = False
        self.rising_edge = False
        if self.state is _ENGAGED:
            self.state = _READY
            self._neutral()

    def _break_sequence(self) -> None:
        """A frame that is not a valid command: the next edge needs two new valid ones."""
        self.prev_engage_req = None
        self.prev_fault_reset = None
        self.rising_edge = False
        self.reset_edge = False

    def _neutral(self) -> None:
        self.pwm = 0.0
        self.integrator = 0.0
        self.io.set_pwm(0.0)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 2 and data[1] in (0, self.node_id) and data[0] in (
                NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self.nmt_reset_command = data[0]

    def _on_host_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.powered:
            return
        with self.lock:
            if bytes(data) == _HOST_OPERATIONAL:
                self.last_host_hb_ns = self.clock.monotonic_ns()
            else:  # stopped, pre-operational, boot-up or malformed: not a live host, now
                self.rejected["host_heartbeat"] += 1
                self.last_host_hb_ns = None

    # ----------------------------------------------------------------- status out

    def _status_bits(self) -> C.StatusBit:
        return C.StatusBit(self._status_bits_int())

    def _status_bits_int(self) -> int:
        """:meth:`_status_bits` as an int (built without the flag's per-bit objects)."""
        b = _VALVE_READY
        # the operator is steering: after an override, and whenever the wheel is held
        # (in READY too, so that the host refuses an engage the VCU would refuse)
        if self.override or abs(self.torque_nm) >= self.p.override_torque_nm:
            b |= _OVERRIDE
        if self.io.engage_switch():
            b |= _ENGAGE_SWITCH
        if self._host_alive(self.clock.monotonic_ns()):
            b |= _HOST_ALIVE
        if self.was_valid:
            b |= _WAS_VALID
        if self.configured >= _CONFIGURED_ALL:  # is_configured
            b |= _CONFIGURED
        return b

    def _status_word(self) -> int:
        return C.status_word(self.state, self._status_bits_int(), self.accepted_seq or 0)

    def _digital_inputs(self) -> int:
        return int(self.io.direction_input()) & _DIRECTION_MASK

    def _error_register(self) -> int:
        if self.state is not C.State.FAULT:
            return 0
        comm = self.fault in (C.Fault.HOST_HEARTBEAT_LOST, C.Fault.COMMAND_TIMEOUT)
        return 0x01 | (0x10 if comm else 0x80)

    def _cmd_age_ms(self) -> int:
        if self.last_valid_cmd_ns is None:
            return 0xFFFF
        return min(0xFFFF, (self.clock.monotonic_ns() - self.last_valid_cmd_ns) // 1_000_000)

    @property
    def is_configured(self) -> bool:
        return self.configured >= _CONFIGURED_ALL

    def _emcy(self, code: C.Fault) -> None:
        self.emcy_sent.append(int(code))
        register = self._error_register() if code is not C.Fault.NONE else 0
        self.node.emcy.send(int(code), register, b"")
        if self.on_emcy is not None:
            self.on_emcy(int(code))

    # ----------------------------------------------------------------- the loop

    def _host_alive(self, now: int) -> bool:
        p = self.p
        hb_ok = (self.last_host_hb_ns is not None
                 and now - self.last_host_hb_ns <= p.host_timeout_s * NS_PER_S)
        cmd_ok = (self.last_valid_cmd_ns is not None
                  and now - self.last_valid_cmd_ns <= p.cmd_timeout_s * NS_PER_S)
        return hb_ok and cmd_ok

    def _enter_fault(self, code: C.Fault) -> None:
        self.state = C.State.FAULT
        self.fault = code
        self.last_fault = code
        self._neutral()
        self._emcy(code)

    def step(self) -> None:
        """One inner-loop step at the clock's now."""
        if not self.powered:
            return
        lock = self.lock
        lock.acquire()  # (not ``with``: it costs twice as much, at the loop's rate)
        try:
            now = self.clock.monotonic_ns()
            dt = (now - self.last_step_ns) / NS_PER_S
            if not dt > MIN_STEP_DT_S:  # max(MIN_STEP_DT_S, dt), as a comparison
                dt = MIN_STEP_DT_S
            self.last_step_ns = now
            # (the NMT state's code: ``nmt.state`` is its name looked up by a property)
            if self._nmt._state == _NMT_INITIALISING:  # NMT reset node / communication
                self.boot(keep_fault=self.nmt_reset_command == NMT_RESET_COMMUNICATION)
                return
            self._sense(now, dt)
            self._supervise(now)
            self._control(dt)
            self.io.set_pwm(self.pwm if self.state is _ENGAGED else 0.0)
            self._transmit(now)
        finally:
            lock.release()

    def _sense(self, now: int, dt: float) -> None:
        p = self.p
        io = self.io
        c = io.was_counts()
        if type(c) is not int:  # (int() of an int is that int: called only when it is not)
            c = int(c)
        self.counts = c
        torque = io.steering_torque_nm()
        self.torque_nm = torque if type(torque) is float else float(torque)
        in_range = p.min_counts <= c <= p.max_counts
        angle = counts_to_angle(c, p)
        # at least one nominal period: a late step followed by an early one must not
        # turn sensor noise into an impossible rate
        rate_dt = dt if dt >= _MIN_RATE_DT_S else _MIN_RATE_DT_S
        prev = self.prev_angle
        rate_ok = True
        if prev is not None and in_range:
            rate = abs(angle - prev) / rate_dt
            rate_ok = rate <= p.max_rate_deg_s * p.rate_margin + RATE_NOISE_DEG_S
        self.was_valid = in_range and rate_ok and self.configured >= _CONFIGURED_ALL
        if self.state is _ENGAGED:
            if not in_range:
                self._enter_fault(C.Fault.WAS_OUT_OF_RANGE)
            elif not rate_ok:
                self._enter_fault(C.Fault.WAS_IMPLAUSIBLE_RATE)
            else:
                self._check_stuck(c, dt)
        if in_range:
            if prev is not None:
                inst = (angle - prev) / rate_dt
                self.angle_rate += RATE_FILTER * (inst - self.angle_rate)
            self.angle_deg = angle
            self.prev_angle = angle
        else:
            self.prev_angle = None
        self.prev_counts = c

    def model_rate_deg_s(self, pwm: float) -> float:
        """The wheel's rate the valve should give at ``pwm`` (a lower bound: flow
        counted from the minimum duty, at most the angle-rate limit)."""
        p = self.p
        span = max(1.0, p.max_pwm - p.min_pwm)
        frac = min(1.0, max(0.0, (abs(pwm) - p.min_pwm) / span))
        return math.copysign(frac * p.max_rate_deg_s, pwm)

    def _check_stuck(self, c: int, dt: float) -> None:
        """A sensor that does not follow the valve: either the valve drove hard for
        ``stuck_time_s`` one way (counted once the model's dead-time window is all
        hard), or the valve model says the wheel went STUCK_TRAVEL_DEG net (slow
        drift), and the sensor moved less than STUCK_MIN_COUNTS meanwhile."""
        p = self.p
        history = self.pwm_history
        history.append(self.pwm)
        delayed = history.popleft()
        if abs(c - self.stuck_ref_counts) >= STUCK_MIN_COUNTS:
            self.stuck_ref_counts = c
            self.stuck_drive_s = 0.0
            self.stuck_travel_deg = 0.0
            return
        # the model moves the wheel only while the valve has driven one way over the
        # whole dead-time window, at the window's slowest rate: a valve that stops or
        # reverses stops the wheel in less than the model's dead time, and a wheel that
        # is turning round stands still for a moment (counting the delayed flow there
        # faulted a healthy sensor on a hard reversal)
        # the window's extremes (min and max of the history, then the delayed duty: the
        # comparisons of min((*history, delayed)) and max(...), in their order)
        lo = min(history)
        if delayed < lo:
            lo = delayed
        hi = max(history)
        if delayed > hi:
            hi = delayed
        if lo > 0 or hi < 0:  # all of it one way (a duty is never NaN)
            slowest = lo if lo > 0 else hi  # the smallest |duty|
            # in a valve test the deadband is unknown (it is what is measured): no flow
            # model, and driving hard is from the test stuck duty
            if not self.valve_test:
                self.stuck_travel_deg += self.model_rate_deg_s(slowest) * dt
            hard = p.test_stuck_pwm if self.valve_test else STUCK_DRIVE_FACTOR * p.min_pwm
            if abs(slowest) >= hard:
                self.stuck_drive_s += dt  # driving hard one way, longer than the dead time
            else:
                self.stuck_drive_s = 0.0
        else:
            self.stuck_drive_s = 0.0
        if (self.stuck_drive_s >= p.stuck_time_s
                or abs(self.stuck_travel_deg) >= STUCK_TRAVEL_DEG):
            self._enter_fault(C.Fault.WAS_STUCK)

    def _reset_stuck(self) -> None:
        self.stuck_drive_s = 0.0
        self.stuck_travel_deg = 0.0
        self.stuck_ref_counts = self.counts
        self.pwm_history = collections.deque([0.0] * len(self.pwm_history))

    def _supervise(self, now: int) -> None:
        p = self.p
        operational = self._nmt._state == _NMT_OPERATIONAL  # (as in step)
        # (the state read once, and again after each call that may send a frame: the
        # frame's receivers run before it returns, on the simulator's hub)
        state = self.state
        if state is _BOOT and operational and self.is_configured and self.was_valid:
            self.state = state = _READY
        if not operational and state in (_READY, _ENGAGED):
            self.state = state = _BOOT  # FAULT stays FAULT: only a reset node clears it
            self._neutral()
        hb = self.last_host_hb_ns
        hb_lost = hb is None or now - hb > p.host_timeout_s * NS_PER_S
        cmd = self.last_valid_cmd_ns
        cmd_lost = cmd is None or now - cmd > p.cmd_timeout_s * NS_PER_S
        edge, self.rising_edge = self.rising_edge, False
        reset, self.reset_edge = self.reset_edge, False
        # operator: torque on the wheel, or the wheel away from the target and moving
        # against the valve (a wheel that only lags behind the valve is not an override)
        torque = abs(self.torque_nm) >= p.override_torque_nm
        pwm, rate = self.pwm, self.angle_rate
        against = (abs(pwm) >= p.min_pwm and pwm * rate < 0
                   and abs(rate) > OVERRIDE_MIN_RATE_DEG_S)
        dev = abs(self.angle_deg - self.target_rl_deg) > p.override_tol_deg and against
        if state is _ENGAGED and (torque or dev):
            if self.override_since_ns is None:
                self.override_since_ns = now
            if now - self.override_since_ns >= p.override_time_s * NS_PER_S:
                self.state = _READY
                self.override = True
                self.override_until_ns = now + int(OVERRIDE_HOLD_S * NS_PER_S)
                self.last_fault = C.Fault.OPERATOR_OVERRIDE
                self._emcy(C.Fault.OPERATOR_OVERRIDE)
                state = self.state
        else:
            self.override_since_ns = None
        if self.override and now > self.override_until_ns and not torque:
            self.override = False
        # the direction selector the VCU reads itself: it steers only going forward,
        # whatever the host (or a forged status frame) says
        d = self.io.direction_input()
        forward = ((d if type(d) is int else int(d)) & 0x3) == _FORWARD
        if state is _ENGAGED:
            if hb_lost:
                self._enter_fault(C.Fault.HOST_HEARTBEAT_LOST)
            elif cmd_lost:
                self._enter_fault(C.Fault.COMMAND_TIMEOUT)
            elif not self.engage_req:
                self.state = _READY
            elif self.valve_test and not self.io.engage_switch():
                self.state = _READY  # the test runs only while the operator holds
                self._neutral()
            elif not forward:  # the selector left forward: the VCU's own interlock
                self.state = _READY
                self.last_fault = C.Fault.NOT_FORWARD
                self._emcy(C.Fault.NOT_FORWARD)
        elif state is _FAULT:
            # left only by a fault reset edge once the cause is gone, to READY (an engage
            # edge in the same step is dropped: never straight to ENGAGED)
            if reset and self.was_valid and not hb_lost and not cmd_lost and self.is_configured:
                self.state = _READY
                self.fault = C.Fault.NONE
                self._emcy(C.Fault.NONE)  # error reset
        elif state is _READY and edge and self.engage_req:
            ok = (self.was_valid and not hb_lost and not cmd_lost and not self.override
                  and not torque and self.is_configured and forward
                  and (not self.test_req or self.io.engage_switch()))
            if ok:
                self.state = _ENGAGED
                self.valve_test = self.test_req
                self.target_rl_deg = self.angle_deg
                self.integrator = 0.0
                self._reset_stuck()
            elif not self.is_configured:
                self._emcy(C.Fault.NOT_CONFIGURED)
        elif state is _BOOT and edge and not self.is_configured:
            self._emcy(C.Fault.NOT_CONFIGURED)

    def _control(self, dt: float) -> None:
        p = self.p
        if self.state is not _ENGAGED:
            self.pwm = 0.0
            self.integrator = 0.0
            self.target_rl_deg = self.angle_deg
            return
        if self.valve_test:
            self._control_test()
            return
        step = p.max_rate_deg_s * dt
        # the target rate-limited: max(-step, min(step, error)), as comparisons
        rl = self.target_rl_deg
        err_t = self.target_deg - rl
        if not err_t < step:
            err_t = step
        if not err_t > -step:
            err_t = -step
        self.target_rl_deg = rl = rl + err_t
        err = rl - self.angle_deg
        if abs(err) <= p.deadband_deg:
            self.pwm = 0.0
            return
        # deadband compensation: the minimum duty opens the valve, P + I act beyond it
        u = _copysign(p.min_pwm, err) + p.kp * err + p.ki * self.integrator
        hi = p.max_pwm
        if abs(u) < hi:  # integrate only when not saturated (anti-windup)
            self.integrator += err * dt
        # max(-hi, min(hi, u)), as comparisons
        u = u if u < hi else hi
        self.pwm = u if u > -hi else -hi

    def _control_test(self) -> None:
        """Valve test: the host's duty as it comes, bounded by the maximum PWM, and
        neutral where it would drive the wheel further out beyond the test limit."""
        p = self.p
        self.target_rl_deg = self.angle_deg  # no position loop: no angle to deviate from
        self.integrator = 0.0
        duty = max(-p.max_pwm, min(p.max_pwm, self.test_duty))
        limit = min(p.test_limit_deg, p.max_angle_deg)
        if abs(self.angle_deg) >= limit and duty * self.angle_deg > 0:
            duty = 0.0
        self.pwm = duty

    def _transmit(self, now: int) -> None:
        nmt = self._nmt  # (its state's code, as in step)
        # (the parameters are read again after each send: a frame's receivers run
        # before it returns, on the simulator's hub, and may have written one)
        if now >= self.next_hb_ns and self.p.heartbeat_period_s > 0:
            self.network.send_message(C.HEARTBEAT_BASE + self.node_id,
                                      _HEARTBEAT_FRAMES.get(nmt._state, _HEARTBEAT_PREOPERATIONAL))
            period = int(self.p.heartbeat_period_s * NS_PER_S)
            # max(next + period, now - period): never more than a period behind
            due = self.next_hb_ns + period
            self.next_hb_ns = now - period if now - period > due else due
        if now >= self.next_tpdo_ns and nmt._state == _NMT_OPERATIONAL:
            # the status PDOs' bytes straight from the loop's values (what _status_word,
            # _cmd_age_ms and _digital_inputs give, clamped as _i16 does)
            state = self.state
            seq = self.accepted_seq or 0
            # (``state & 0x3`` is ``int(state) & 0x3``: an IntEnum's bits are its value's,
            # without int()'s conversion of the enum; the fault likewise packs as its value)
            word = ((state & 0x3) | (self._status_bits_int() & 0xFC)
                    | ((seq & 0xFF) << 8))
            # (the angle, duty and torque clamped as _i16 does, inline)
            pwm = round(self.pwm * _CENTI) if state is _ENGAGED else 0
            angle = round(self.angle_deg * _CENTI)
            t1 = _TPDO1_PACK(word, -32768 if angle < -32768 else 32767 if angle > 32767 else angle,
                             -32768 if pwm < -32768 else 32767 if pwm > 32767 else pwm,
                             self.last_fault)
            counts = self.counts
            torque = round(self.torque_nm * _CENTI)
            last_cmd = self.last_valid_cmd_ns
            age = (0xFFFF if last_cmd is None
                   else (self.clock.monotonic_ns() - last_cmd) // 1_000_000)
            d = self.io.direction_input()
            t2 = _TPDO2_PACK(0 if counts < 0 else 65535 if counts > 65535 else counts,
                             -32768 if torque < -32768 else 32767 if torque > 32767 else torque,
                             age if age < 0xFFFF else 0xFFFF,
                             (d if type(d) is int else int(d)) & _DIRECTION_MASK)
            self.network.send_message(C.TPDO1_BASE + self.node_id, t1)
            self.network.send_message(C.TPDO2_BASE + self.node_id, t2)
            period = int(self.p.status_period_s * NS_PER_S)
            due = self.next_tpdo_ns + period
            self.next_tpdo_ns = now - period if now - period > due else due
