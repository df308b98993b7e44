"""The ISOBUS guidance contract (ISO 11783-7, TECU class 3), as one table.

The facts are those of ``shared/spec/ISOBUS_GUIDANCE.md``: J1939 framing on
29-bit identifiers, the Guidance System Command (0xAD00, this host -> the
tractor's steering controller) and Guidance Machine Info (0xAC00, the
controller -> this host) every 100 ms, the tractor's speed messages, and
address claim (ISO 11783-5). Every message is single-frame (8 bytes): no
transport protocol. The host driver (``drivers/isobus_vcu.py``) and the
simulated controller (``firmware_bridge/tecu.py``) both encode and decode
here, so they cannot drift apart.

Sign convention (the spec's "known trap", decided here once): a positive
ISOBUS curvature turns the machine to the driver's **right** while driving
forward (AgIsoStack++'s definition; ROS2ISOBUS has it the other way round).
rowpilot's wheel angles are left positive, so a front-steered machine's
curvature is ``-tan(delta) / L``; a rear-steered one turns right when its
rear wheels go left, so its curvature is ``+tan(delta) / L``.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

# --------------------------------------------------------------------------- J1939 framing

PGN_GUIDANCE_SYSTEM_COMMAND = 0xAD00  # 44288: guidance computer -> steering controller
PGN_GUIDANCE_MACHINE_INFO = 0xAC00  # 44032: steering controller -> guidance computer
PGN_WHEEL_BASED_SPEED = 0xFE48  # 65096
PGN_GROUND_BASED_SPEED = 0xFE49  # 65097
PGN_MACHINE_SELECTED_SPEED = 0xF022  # 61474
PGN_ADDRESS_CLAIMED = 0xEE00  # 60928
PGN_REQUEST = 0xEA00  # 59904

GUIDANCE_PRIORITY = 3  # both guidance messages
SPEED_PRIORITY = 3
ADDRESS_CLAIM_PRIORITY = 6
GLOBAL_ADDRESS = 0xFF
NULL_ADDRESS = 0xFE  # "cannot claim": the source of a control function that lost
MAX_CLAIM_ADDRESS = 0xFD
FRAME_BYTES = 8  # every message here: a shorter or longer frame is garbled

GUIDANCE_PERIOD_S = 0.100  # both guidance messages and the speed messages
#: Guidance Machine Info older than this is stale (AgIsoStack++'s 50 ms of tolerance on
#: its 100 ms period): the same reaction as a lost VCU
GUIDANCE_MACHINE_INFO_STALE_S = 0.150
#: ISO 11783-5: a control function may send other messages this long after its claim,
#: unless contested meanwhile
ADDRESS_CLAIM_WAIT_S = 0.250

# agricultural steering controller as AgOpenGPS's firmware addresses it; its own claim 0x1C
DEFAULT_TECU_ADDRESS = 0x13
DEFAULT_HOST_ADDRESS = 0x1C
DEFAULT_TRACTOR_ADDRESS = 0xF0  # the tractor ECU: wheel-based and machine selected speed


def can_id(priority: int, pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> int:
    """The 29-bit identifier of a J1939 frame. PDU1 PGNs (PF < 240) carry the
    destination in the PS byte; PDU2 PGNs are broadcast and ignore ``destination``."""
    pf = (pgn >> 8) & 0xFF
    if pf < 240:
        pgn = (pgn & 0x3FF00) | (destination & 0xFF)
    return ((priority & 0x7) << 26) | ((pgn & 0x3FFFF) << 8) | (source & 0xFF)


@dataclass(frozen=True)
class FrameId:
    """A decoded 29-bit identifier."""

    priority: int
    pgn: int  # the PS byte cleared for PDU1
    source: int
    destination: int  # GLOBAL_ADDRESS for PDU2


def parse_id(identifier: int) -> FrameId:
    """Decode a 29-bit identifier into priority, PGN, source and destination."""
    sa = identifier & 0xFF
    ps = (identifier >> 8) & 0xFF
    pf = (identifier >> 16) & 0xFF
    dp = (identifier >> 24) & 0x3
    prio = (identifier >> 26) & 0x7
    if pf < 240:
        return FrameId(prio, (dp << 16) | (pf << 8), sa, ps)
    return FrameId(prio, (dp << 16) | (pf << 8) | ps, sa, GLOBAL_ADDRESS)


# --------------------------------------------------------------------------- curvature

CURVATURE_KM_PER_BIT = 0.25  # km^-1 per bit
CURVATURE_OFFSET_KM = -8032.0  # raw 32128 is straight ahead
CURVATURE_MIN_KM = -8032.0
CURVATURE_MAX_KM = 8031.75
CURVATURE_RAW_MAX = 0xFAFF  # above: error / not available (J1939 16-bit ranges)
CURVATURE_NOT_AVAILABLE_RAW = 0xFFFF


def encode_curvature(curvature_km: float) -> int:
    """km^-1 (right positive) to the raw 16-bit value, clamped to the message's range.

    :raises ValueError: not finite (never sent).
    """
    if not math.isfinite(curvature_km):
        raise ValueError("curvature is not finite")
    c = min(CURVATURE_MAX_KM, max(CURVATURE_MIN_KM, curvature_km))
    return int(round((c - CURVATURE_OFFSET_KM) / CURVATURE_KM_PER_BIT))


def decode_curvature(raw: int) -> float | None:
    """Raw 16-bit value to km^-1 (right positive); None for error / not available."""
    if not 0 <= raw <= CURVATURE_RAW_MAX:
        return None
    return raw * CURVATURE_KM_PER_BIT + CURVATURE_OFFSET_KM


def curvature_from_wheel_angle(angle_deg: float, wheelbase_m: float, steered_front: bool
                               ) -> float:
    """ISOBUS curvature (km^-1, right positive) of a wheel angle (deg, left positive)."""
    k_left = math.tan(math.radians(angle_deg)) / wheelbase_m  # 1/m, front steer
    if not steered_front:
        k_left = -k_left  # rear wheels to the left turn the machine right
    return -1000.0 * k_left


def wheel_angle_from_curvature(curvature_km: float, wheelbase_m: float, steered_front: bool
                               ) -> float:
    """The wheel angle (deg, left positive) that drives ``curvature_km`` (right positive)."""
    k_left = -curvature_km / 1000.0
    if not steered_front:
        k_left = -k_left
    return math.degrees(math.atan(k_left * wheelbase_m))


# --------------------------------------------------------------------------- two-bit states

class TwoBit(enum.IntEnum):
    """The J1939 two-bit state: off/passive, on/active, error, not available."""

    OFF = 0
    ON = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class CommandStatus(enum.IntEnum):
    """Guidance System Command byte 2, bits 0-1."""

    NOT_INTENDED = 0
    INTENDED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class Direction(enum.IntEnum):
    """The machine's direction of travel in the speed messages (byte 7, bits 0-1)."""

    REVERSE = 0
    FORWARD = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class LimitStatus(enum.IntEnum):
    """Guidance Machine Info byte 3, bits 5-7."""

    NOT_LIMITED = 0
    OPERATOR_LIMITED = 1  # operator limited/controlled: the request cannot be implemented
    LIMITED_HIGH = 2
    LIMITED_LOW = 3
    # 4-5 reserved, 6 non-recoverable fault, 7 not available
    NON_RECOVERABLE_FAULT = 6
    NOT_AVAILABLE = 7


# --------------------------------------------------------------------------- exit reasons

class Reaction(enum.Enum):
    """What the supervisor does with an exit reason while engaged (and at entry: it
    blocks): ``soft`` disengages to DISENGAGED, ``immediate`` to FAULT with an alarm."""

    SOFT = "soft"
    IMMEDIATE = "immediate"


@dataclass(frozen=True)
class ExitReason:
    code: int
    event: str  # the supervisor's event code
    reaction: Reaction
    text: str


_S, _I = Reaction.SOFT, Reaction.IMMEDIATE
EXIT_REASONS: tuple[ExitReason, ...] = (
    ExitReason(1, "tecu_operator_not_present", _I, "operator presence not detected"),
    ExitReason(2, "tecu_implement_released", _I, "an implement released control"),
    ExitReason(3, "operator_override", _S, "operator override: the operator steered"),
    ExitReason(4, "tecu_control_not_in_position", _I,
               "operator control not in a valid position"),
    ExitReason(5, "tecu_command_timeout", _I, "remote command timeout: the controller missed "
                                              "this host's Guidance System Command"),
    ExitReason(6, "tecu_command_invalid", _I, "remote command out of range or invalid"),
    ExitReason(7, "tecu_not_calibrated", _I, "steering not calibrated"),
    ExitReason(8, "tecu_operator_control_fault", _I, "operator control fault"),
    ExitReason(9, "tecu_function_fault", _I, "steering function fault"),
    ExitReason(20, "tecu_oil_level_low", _I, "hydraulic oil level too low"),
    ExitReason(21, "tecu_oil_temperature_low", _I, "hydraulic oil temperature too low"),
    ExitReason(22, "tecu_gear_not_allowed", _I, "transmission gear does not allow remote "
                                                "commands"),
    ExitReason(23, "tecu_speed_too_low", _S, "speed too low for the steering controller"),
    ExitReason(24, "tecu_speed_too_high", _I, "speed too high for the steering controller"),
    ExitReason(25, "tecu_alternate_guidance", _I, "another guidance system is active"),
    ExitReason(26, "tecu_diagnostic_mode", _I, "control unit in diagnostic mode"),
    ExitReason(62, "tecu_exit_error", _I, "the controller reports an error as exit reason"),
)
EXIT_BY_CODE: dict[int, ExitReason] = {r.code: r for r in EXIT_REASONS}
EXIT_ALL_CLEAR = 0
EXIT_NOT_AVAILABLE = 63  # a controller that does not report the field: no reason (readiness
#                          still gates engagement)
#: a code the table does not know (reserved values): a fault, the machine is not steered
EXIT_UNKNOWN = ExitReason(-1, "tecu_exit_unknown", _I, "an exit reason code this host "
                                                       "does not know")


def exit_reason(code: int) -> ExitReason | None:
    """The table's row for an exit reason code; None for all clear or not available."""
    if code in (EXIT_ALL_CLEAR, EXIT_NOT_AVAILABLE):
        return None
    return EXIT_BY_CODE.get(code, EXIT_UNKNOWN)


# --------------------------------------------------------------------------- messages

_CURV = struct.Struct("<H")


def encode_command(curvature_km: float, status: CommandStatus) -> bytes:
    """Guidance System Command: bytes 0-1 curvature, byte 2 bits 0-1 the status, the
    other bits and bytes 0xFF."""
    return (_CURV.pack(encode_curvature(curvature_km))
            + bytes([0xFC | int(status)]) + b"\xff" * 5)


@dataclass(frozen=True)
class Command:
    curvature_km: float | None
    status: CommandStatus


def decode_command(data: bytes) -> Command:
    """:raises ValueError: not 8 bytes."""
    if len(data) != FRAME_BYTES:
        raise ValueError(f"guidance command of {len(data)} bytes")
    (raw,) = _CURV.unpack_from(data)
    return Command(decode_curvature(raw), CommandStatus(data[2] & 0x3))


@dataclass(frozen=True)
class MachineInfo:
    """Guidance Machine Info, decoded.

    :ivar curvature_km: estimated curvature (right positive), None when not available.
    """

    curvature_km: float | None
    lockout: TwoBit = TwoBit.OFF
    readiness: TwoBit = TwoBit.OFF
    input_position: TwoBit = TwoBit.NOT_AVAILABLE
    reset_request: TwoBit = TwoBit.OFF
    limit: int = LimitStatus.NOT_LIMITED
    exit_code: int = EXIT_ALL_CLEAR
    engage_switch: TwoBit = TwoBit.NOT_AVAILABLE


def encode_machine_info(mi: MachineInfo) -> bytes:
    raw = (CURVATURE_NOT_AVAILABLE_RAW if mi.curvature_km is None
           else encode_curvature(mi.curvature_km))
    b2 = (int(mi.lockout) | int(mi.readiness) << 2 | int(mi.input_position) << 4
          | int(mi.reset_request) << 6)
    b3 = 0x1F | (int(mi.limit) & 0x7) << 5
    b4 = (mi.exit_code & 0x3F) | (int(mi.engage_switch) & 0x3) << 6
    return _CURV.pack(raw) + bytes([b2, b3, b4]) + b"\xff" * 3


def decode_machine_info(data: bytes) -> MachineInfo:
    """:raises ValueError: not 8 bytes."""
    if len(data) != FRAME_BYTES:
        raise ValueError(f"guidance machine info of {len(data)} bytes")
    (raw,) = _CURV.unpack_from(data)
    b2, b3, b4 = data[2], data[3], data[4]
    return MachineInfo(
        curvature_km=decode_curvature(raw), lockout=TwoBit(b2 & 3),
        readiness=TwoBit((b2 >> 2) & 3), input_position=TwoBit((b2 >> 4) & 3),
        reset_request=TwoBit((b2 >> 6) & 3), limit=(b3 >> 5) & 0x7, exit_code=b4 & 0x3F,
        engage_switch=TwoBit((b4 >> 6) & 3))


SPEED_MPS_PER_BIT = 0.001  # mm/s
SPEED_RAW_MAX = 0xFAFF


@dataclass(frozen=True)
class Speed:
    """Wheel-based or machine selected speed: magnitude (m/s, None: not available)
    and the machine's direction of travel."""

    speed_mps: float | None
    direction: Direction


def encode_speed(speed_mps: float, direction: Direction, distance_m: float = 0.0) -> bytes:
    """Wheel-based speed / machine selected speed layout: bytes 0-1 mm/s, 2-5 mm,
    byte 7 bits 0-1 the direction (byte 6 and the other bits of byte 7: 0xFF)."""
    raw = min(SPEED_RAW_MAX, max(0, round(abs(speed_mps) / SPEED_MPS_PER_BIT)))
    dist = int(max(0.0, distance_m) * 1000) & 0xFFFFFFFF
    return struct.pack("<HIB", raw, dist, 0xFF) + bytes([0xFC | int(direction)])


def decode_speed(data: bytes) -> Speed:
    """:raises ValueError: not 8 bytes."""
    if len(data) != FRAME_BYTES:
        raise ValueError(f"speed message of {len(data)} bytes")
    raw = int.from_bytes(data[0:2], "little")
    v = raw * SPEED_MPS_PER_BIT if raw <= SPEED_RAW_MAX else None
    return Speed(v, Direction(data[7] & 0x3))


# --------------------------------------------------------------------------- NAME

@dataclass(frozen=True)
class Name:
    """The 64-bit ISO 11783-5 NAME; the lower value wins a contested address."""

    identity_number: int  # 21 bits
    manufacturer_code: int  # 11 bits
    function: int  # 8 bits
    device_class: int  # 7 bits
    industry_group: int = 2  # agriculture
    function_instance: int = 0  # 5 bits
    ecu_instance: int = 0  # 3 bits
    device_class_instance: int = 0  # 4 bits
    self_configurable: bool = False  # arbitrary address capable

    def value(self) -> int:
        return ((self.identity_number & 0x1FFFFF)
                | (self.manufacturer_code & 0x7FF) << 21
                | (self.ecu_instance & 0x7) << 32
                | (self.function_instance & 0x1F) << 35
                | (self.function & 0xFF) << 40
                | (self.device_class & 0x7F) << 49
                | (self.device_class_instance & 0xF) << 56
                | (self.industry_group & 0x7) << 60
                | int(self.self_configurable) << 63)

    def to_bytes(self) -> bytes:
        return self.value().to_bytes(8, "little")


def name_value(data: bytes) -> int:
    """:raises ValueError: not 8 bytes."""
    if len(data) != FRAME_BYTES:
        raise ValueError(f"address claim of {len(data)} bytes")
    return int.from_bytes(data, "little")


def request_pgn(data: bytes) -> int | None:
    """The PGN a Request asks for (3 bytes little endian), None when garbled."""
    if not 3 <= len(data) <= FRAME_BYTES:  # 3 bytes, padded up to 8 by some stacks
        return None
    return int.from_bytes(data[0:3], "little")


# --------------------------------------------------------------------------- address claim

class ClaimState(enum.Enum):
    IDLE = "idle"
    CLAIMING = "claiming"  # claim sent, waiting ADDRESS_CLAIM_WAIT_S for a contest
    CLAIMED = "claimed"
    LOST = "lost"  # a lower NAME holds the address: silent but for "cannot claim"


Send = Callable[[int, bytes], None]


class AddressClaim:
    """One control function's claim of a fixed address (not arbitrary-address capable).

    Pure but for ``send``; time comes in (``now_ns``). A claim from another NAME for
    the same address is answered: ours lower, re-claimed; theirs lower, this control
    function loses, sends "cannot claim" (source 254) and falls silent for good.
    """

    def __init__(self, name: Name, address: int, send: Send) -> None:
        self.name = name
        self.address = address
        self.send = send
        self.state = ClaimState.IDLE
        self.claimed_ns = 0
        self.contests = 0  # claims for our address by another NAME
        self.reclaims = 0

    def start(self, now_ns: int) -> None:
        """Send the claim; :meth:`may_send` after ADDRESS_CLAIM_WAIT_S uncontested."""
        self.state = ClaimState.CLAIMING
        self.claimed_ns = now_ns
        self._send_claim()

    def _send_claim(self) -> None:
        self.send(can_id(ADDRESS_CLAIM_PRIORITY, PGN_ADDRESS_CLAIMED, self.address),
                  self.name.to_bytes())

    def _send_cannot_claim(self) -> None:
        self.send(can_id(ADDRESS_CLAIM_PRIORITY, PGN_ADDRESS_CLAIMED, NULL_ADDRESS),
                  self.name.to_bytes())

    def may_send(self, now_ns: int) -> bool:
        """This control function holds its address (other messages may go out)."""
        if self.state is ClaimState.CLAIMING and \
                now_ns - self.claimed_ns >= ADDRESS_CLAIM_WAIT_S * 1e9:
            self.state = ClaimState.CLAIMED
        return self.state is ClaimState.CLAIMED

    def on_claim(self, source: int, data: bytes) -> None:
        """Another Address Claimed frame heard (the bus does not echo our own)."""
        if source != self.address or self.state in (ClaimState.IDLE, ClaimState.LOST):
            return
        other = name_value(data)
        if other == self.name.value():
            return  # our own NAME: a bus that echoes
        self.contests += 1
        if self.name.value() < other:
            self.reclaims += 1
            self._send_claim()  # ours wins: re-claim (the other must yield)
        else:
            self.state = ClaimState.LOST
            self._send_cannot_claim()

    def on_request(self, pgn: int, destination: int) -> None:
        """A Request for Address Claimed, global or to us: answered."""
        if pgn != PGN_ADDRESS_CLAIMED or destination not in (GLOBAL_ADDRESS, self.address):
            return
        if self.state is ClaimState.LOST:
            self._send_cannot_claim()
        elif self.state is not ClaimState.IDLE:
            self._send_claim()
