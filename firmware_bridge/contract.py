"""The steering VCU's CANopen contract, as one table.

This module is the single source of truth: the EDS shipped beside it
(``rowpilot_vcu.eds``), the reference page ``docs/vcu-contract.md``, the host
driver and the simulated firmware all come from it. Regenerate both files
with ``python -m firmware_bridge.contract``; a test fails when they drift.

Scaling: angles in 0.01 deg (left positive), PWM duty in 0.01 % (signed,
positive steers left), rates in 0.01 deg/s, torque in 0.01 N m.
"""

from __future__ import annotations

import enum
import pickle
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # canopen only where the dictionary is loaded: the host's step and the
    import canopen  # mock backends import this module for its constants alone

HERE = Path(__file__).resolve().parent
EDS_PATH = HERE / "rowpilot_vcu.eds"
DOC_PATH = HERE.parent / "docs" / "vcu-contract.md"

VENDOR_ID = 0x00524F57  # "ROW"
PRODUCT_CODE = 0x00005643  # "VC"
REVISION = 0x00010000  # 1.0: the host refuses another major revision
HOST_NODE_ID = 0x01
DEFAULT_NODE_ID = 0x20

# NMT states in heartbeat messages (CiA 301)
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# scaling of the integer objects
CENTI = 100.0
MILLI = 1000.0
ACKERMANN_SCALE = 1e5  # 0x2400:3 holds gain * 1e5 (per degree)

# the static PDO mapping (0x1600, 0x1A00, 0x1A01), packed without a lookup per field
RPDO1 = struct.Struct("<hH")  # target angle, control word
TPDO1 = struct.Struct("<HhhH")  # status word, actual angle, PWM duty, fault code
TPDO2 = struct.Struct("<HhHH")  # WAS counts, torque, host command age, digital inputs

# the VCU accepts a consumer heartbeat (0x1016:1) only for this host, within these bounds
HOST_TIMEOUT_MIN_MS = 50  # shorter: a single late host tick would fault a healthy host
HOST_TIMEOUT_MAX_MS = 1000  # longer: a dead host would steer the tractor blind for too long

#: host ticks after the engage edge within which the VCU's status must say ENGAGED with the
#: host's own counter echoed (status word bits 8-15); else the host takes the engage as failed
ENGAGE_CONFIRM_TICKS = 2

# COB-ID bases (CiA 301 predefined connection set)
EMCY_BASE, TPDO1_BASE, RPDO1_BASE, TPDO2_BASE, HEARTBEAT_BASE = 0x80, 0x180, 0x200, 0x280, 0x700


class State(enum.IntEnum):
    """Bits 0-1 of the status word."""

    BOOT = 0
    READY = 1
    ENGAGED = 2
    FAULT = 3


class StatusBit(enum.IntFlag):
    """Bits 2-7 of the status word (bits 8-15: the last accepted sequence counter)."""

    OVERRIDE = 1 << 2  # the operator is steering
    VALVE_READY = 1 << 3
    ENGAGE_SWITCH = 1 << 4  # the operator's engage button is pressed
    HOST_ALIVE = 1 << 5  # host heartbeat and commands within their timeouts
    WAS_VALID = 1 << 6
    CONFIGURED = 1 << 7  # limits, gains and WAS calibration received since boot


ENGAGE_BIT = 0x0001  # control word bit 0; bits 8-15: sequence counter
FAULT_RESET_BIT = 0x0002  # control word bit 1: a rising edge leaves FAULT (to READY)
#: the VCU's inner loop (Hz): its heartbeats and status frames leave from its steps, and a
#: command acts at the first step after it arrives (the host times a valve test from that)
INNER_LOOP_HZ = 100
#: control word bit 2: valve test (open loop): the RPDO's first field is a PWM duty
VALVE_TEST_BIT = 0x0004


class Input(enum.IntFlag):
    """Digital inputs (TPDO2 word 4, object 0x2107): the tractor's direction selector.
    Both or neither set: direction unknown."""

    FORWARD = 1
    REVERSE = 2


class Fault(enum.IntEnum):
    """EMCY error codes (and the fault code object 0x2104)."""

    NONE = 0x0000
    HOST_HEARTBEAT_LOST = 0x8130  # CiA 301: life guard or heartbeat error
    COMMAND_TIMEOUT = 0xFF01  # no valid command (counter +1) within the timeout
    COMMAND_OUT_OF_LIMITS = 0xFF02  # a command beyond the limits, not applied
    SEQUENCE_ERROR = 0xFF03  # while engaged, an engage command whose counter is not +1
    WAS_OUT_OF_RANGE = 0xFF10
    WAS_STUCK = 0xFF11
    WAS_IMPLAUSIBLE_RATE = 0xFF12
    OPERATOR_OVERRIDE = 0xFF20  # disengaged by the operator (not latched)
    NOT_FORWARD = 0xFF30  # the direction selector does not read forward (not latched)
    NOT_CONFIGURED = 0xFF40  # engage asked before limits, gains and calibration arrived


FAULT_TEXT = {
    Fault.NONE: "no fault",
    Fault.HOST_HEARTBEAT_LOST: "host heartbeat lost",
    Fault.COMMAND_TIMEOUT: "no valid host command (counter +1) within the command timeout",
    Fault.COMMAND_OUT_OF_LIMITS: "host command beyond the configured limits",
    Fault.SEQUENCE_ERROR: "engage command whose counter is not the last one + 1 (a repeated, "
                          "skipped or foreign counter) while engaged",
    Fault.WAS_OUT_OF_RANGE: "wheel-angle sensor out of its calibrated range",
    Fault.WAS_STUCK: "wheel-angle sensor stuck while the valve drives",
    Fault.WAS_IMPLAUSIBLE_RATE: "wheel-angle sensor changes faster than the steering can",
    Fault.OPERATOR_OVERRIDE: "operator override: disengaged",
    Fault.NOT_FORWARD: "direction selector not forward: engage refused or ended",
    Fault.NOT_CONFIGURED: "engage refused: not configured",
}

#: faults that latch the FAULT state (override and refused commands do not)
LATCHING = frozenset({Fault.HOST_HEARTBEAT_LOST, Fault.COMMAND_TIMEOUT, Fault.SEQUENCE_ERROR,
                      Fault.WAS_OUT_OF_RANGE, Fault.WAS_STUCK, Fault.WAS_IMPLAUSIBLE_RATE})


def fault_name(code: int) -> str:
    try:
        return Fault(code).name
    except ValueError:
        return f"UNKNOWN_0x{code:04X}"


# --------------------------------------------------------------------------- the table

BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x01, 0x02, 0x03, 0x04
UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING = 0x05, 0x06, 0x07, 0x09
TYPE_NAME = {BOOLEAN: "BOOLEAN", INTEGER8: "INTEGER8", INTEGER16: "INTEGER16",
             INTEGER32: "INTEGER32", UNSIGNED8: "UNSIGNED8", UNSIGNED16: "UNSIGNED16",
             UNSIGNED32: "UNSIGNED32", VISIBLE_STRING: "VISIBLE_STRING"}


@dataclass(frozen=True)
class Var:
    """One variable (an object, or one sub-index of a record)."""

    name: str
    dtype: int
    access: str  # ro | rw | wo | const
    default: int | str
    unit: str = ""
    pdo: bool = False
    low: int | None = None
    high: int | None = None
    doc: str = ""


@dataclass(frozen=True)
class Obj:
    index: int
    name: str
    var: Var | None = None  # a VAR object
    subs: tuple[Var, ...] = ()  # a RECORD (sub 1..n; sub 0 is the count)
    array: bool = False


def _id(node: int, base: int) -> int:
    return base + node


def objects(node_id: int = DEFAULT_NODE_ID) -> tuple[Obj, ...]:
    """The whole object dictionary for a VCU at ``node_id``."""
    r = "rw"
    return (
        Obj(0x1000, "Device type", Var("Device type", UNSIGNED32, "ro", 0)),
        Obj(0x1001, "Error register", Var("Error register", UNSIGNED8, "ro", 0,
                                          doc="bit 0 generic, 4 communication, 7 manufacturer")),
        Obj(0x1008, "Manufacturer device name",
            Var("Manufacturer device name", VISIBLE_STRING, "const", "rowpilot-vcu")),
        Obj(0x1009, "Manufacturer hardware version",
            Var("Manufacturer hardware version", VISIBLE_STRING, "const", "1.0")),
        Obj(0x100A, "Manufacturer software version",
            Var("Manufacturer software version", VISIBLE_STRING, "const", "1.0.0")),
        Obj(0x1014, "COB-ID EMCY", Var("COB-ID EMCY", UNSIGNED32, "ro", _id(node_id, EMCY_BASE))),
        Obj(0x1016, "Consumer heartbeat time", subs=(
            Var("Consumer heartbeat time 1", UNSIGNED32, r, (HOST_NODE_ID << 16) | 300,
                doc=f"host node id << 16 | host heartbeat timeout in ms; only node "
                    f"{HOST_NODE_ID:#04x} and {HOST_TIMEOUT_MIN_MS}..{HOST_TIMEOUT_MAX_MS} ms "
                    "are accepted"),), array=True),
        Obj(0x1017, "Producer heartbeat time",
            Var("Producer heartbeat time", UNSIGNED16, r, 20, "ms",
                doc="sent from the VCU's own loop")),
        Obj(0x1018, "Identity object", subs=(
            Var("Vendor-ID", UNSIGNED32, "ro", VENDOR_ID),
            Var("Product code", UNSIGNED32, "ro", PRODUCT_CODE),
            Var("Revision number", UNSIGNED32, "ro", REVISION),
            Var("Serial number", UNSIGNED32, "ro", 1))),
        Obj(0x1400, "RPDO1 communication parameter", subs=(
            Var("COB-ID used by RPDO", UNSIGNED32, r, _id(node_id, RPDO1_BASE)),
            Var("Transmission type", UNSIGNED8, r, 0xFF))),
        Obj(0x1600, "RPDO1 mapping parameter", subs=(
            Var("Application object 1", UNSIGNED32, r, 0x20000010),
            Var("Application object 2", UNSIGNED32, r, 0x20010010))),
        Obj(0x1800, "TPDO1 communication parameter", subs=(
            Var("COB-ID used by TPDO", UNSIGNED32, r, _id(node_id, TPDO1_BASE)),
            Var("Transmission type", UNSIGNED8, r, 0xFE),
            Var("Inhibit time", UNSIGNED16, r, 0),
            Var("Reserved", UNSIGNED8, r, 0),
            Var("Event timer", UNSIGNED16, r, 20, "ms", doc="status period"))),
        Obj(0x1801, "TPDO2 communication parameter", subs=(
            Var("COB-ID used by TPDO", UNSIGNED32, r, _id(node_id, TPDO2_BASE)),
            Var("Transmission type", UNSIGNED8, r, 0xFE),
            Var("Inhibit time", UNSIGNED16, r, 0),
            Var("Reserved", UNSIGNED8, r, 0),
            Var("Event timer", UNSIGNED16, r, 20, "ms"))),
        Obj(0x1A00, "TPDO1 mapping parameter", subs=(
            Var("Application object 1", UNSIGNED32, r, 0x21000010),
            Var("Application object 2", UNSIGNED32, r, 0x21010010),
            Var("Application object 3", UNSIGNED32, r, 0x21030010),
            Var("Application object 4", UNSIGNED32, r, 0x21040010))),
        Obj(0x1A01, "TPDO2 mapping parameter", subs=(
            Var("Application object 1", UNSIGNED32, r, 0x21020010),
            Var("Application object 2", UNSIGNED32, r, 0x21050010),
            Var("Application object 3", UNSIGNED32, r, 0x21060010),
            Var("Application object 4", UNSIGNED32, r, 0x21070010))),
        Obj(0x2000, "Target wheel angle", Var(
            "Target wheel angle", INTEGER16, r, 0, "0.01 deg", pdo=True, low=-9000, high=9000,
            doc="left positive; beyond the limit: refused (fault 0xFF02, not latched); in a "
                "valve test the PWM duty, 0.01 %")),
        Obj(0x2001, "Control word", Var(
            "Control word", UNSIGNED16, r, 0, pdo=True,
            doc="bit 0 engage request; bit 1 fault reset; bit 2 valve test (open loop); bits "
                "8-15 sequence counter, +1 every command")),
        Obj(0x2100, "Status word", Var(
            "Status word", UNSIGNED16, "ro", 0, pdo=True,
            doc="bits 0-1 state (0 boot, 1 ready, 2 engaged, 3 fault); 2 override; 3 valve "
                "ready; 4 engage switch; 5 host alive; 6 WAS valid; 7 configured; 8-15 last "
                "accepted sequence counter")),
        Obj(0x2101, "Actual wheel angle", Var("Actual wheel angle", INTEGER16, "ro", 0,
                                              "0.01 deg", pdo=True, doc="left positive")),
        Obj(0x2102, "WAS raw counts", Var("WAS raw counts", UNSIGNED16, "ro", 0, "counts",
                                          pdo=True)),
        Obj(0x2103, "PWM duty", Var("PWM duty", INTEGER16, "ro", 0, "0.01 %", pdo=True,
                                    doc="signed, positive steers left; 0 = valve neutral")),
        Obj(0x2104, "Fault code", Var("Fault code", UNSIGNED16, "ro", 0, pdo=True,
                                      doc="the latched or latest fault (EMCY code)")),
        Obj(0x2105, "Steering wheel torque", Var("Steering wheel torque", INTEGER16, "ro", 0,
                                                 "0.01 N m", pdo=True)),
        Obj(0x2106, "Host command age", Var("Host command age", UNSIGNED16, "ro", 0, "ms",
                                            pdo=True, doc="since the last valid command")),
        Obj(0x2107, "Digital inputs", Var(
            "Digital inputs", UNSIGNED16, "ro", 0, pdo=True,
            doc="direction selector: bit 0 forward, bit 1 reverse (both or neither: unknown)")),
        Obj(0x2200, "Limits", subs=(
            Var("Max wheel angle", UNSIGNED16, r, 3500, "0.01 deg", low=100, high=6000),
            Var("Max wheel angle rate", UNSIGNED16, r, 3000, "0.01 deg/s", low=100,
                high=20000))),
        Obj(0x2300, "Inner loop gains", subs=(
            Var("Proportional gain", UNSIGNED16, r, 800, "0.01 %/deg", high=60000),
            Var("Integral gain", UNSIGNED16, r, 200, "0.01 %/(deg s)", high=60000),
            Var("Minimum PWM", UNSIGNED16, r, 1200, "0.01 %", high=10000,
                doc="duty that breaks the valve's deadband"),
            Var("Maximum PWM", UNSIGNED16, r, 8000, "0.01 %", low=100, high=10000),
            Var("Deadband", UNSIGNED16, r, 20, "0.01 deg", high=500))),
        Obj(0x2400, "WAS calibration", subs=(
            Var("Counts per degree", INTEGER32, r, 20000, "0.001 counts/deg",
                low=-10_000_000, high=10_000_000),
            Var("Zero offset", INTEGER32, r, 204800, "0.01 counts", low=0, high=6_553_500),
            Var("Ackermann correction", INTEGER16, r, 0, "1e-5 /deg", low=-5000, high=5000,
                doc="angle = lin + k * lin * |lin|"),
            Var("Minimum counts", UNSIGNED16, r, 1150, "counts"),
            Var("Maximum counts", UNSIGNED16, r, 2950, "counts"))),
        Obj(0x2600, "Valve test", subs=(
            Var("Test angle limit", UNSIGNED16, r, 1500, "0.01 deg", low=100, high=6000,
                doc="in a valve test, a duty that drives the wheel further out beyond this "
                    "angle is not applied (valve neutral)"),
            Var("Test stuck duty", UNSIGNED16, r, 5000, "0.01 %", low=1000, high=10000,
                doc="in a valve test, a duty at least this large for the WAS stuck time "
                    "with the sensor still is a stuck sensor (the deadband is what the test "
                    "measures: the minimum PWM cannot tell)"))),
        Obj(0x2500, "Supervision", subs=(
            Var("Command timeout", UNSIGNED16, r, 300, "ms", low=20, high=5000),
            Var("Override torque threshold", UNSIGNED16, r, 300, "0.01 N m", low=50, high=1000,
                doc="bounded: a threshold no hand reaches would disable the override"),
            Var("Override angle tolerance", UNSIGNED16, r, 300, "0.01 deg", low=50, high=1000),
            Var("Override time", UNSIGNED16, r, 30, "ms", high=1000),
            Var("WAS stuck time", UNSIGNED16, r, 80, "ms", low=10, high=5000,
                doc="of hard driving (twice the minimum duty) without the sensor moving; "
                    "counted once the valve has driven one way for its dead time "
                    "(0x2500:7). A slow drift faults sooner: when the valve model (flow "
                    "from the minimum duty, 0x2500:7 late) says the wheel went 0.3 deg and "
                    "the sensor moved less than 2 counts"),
            Var("WAS rate margin", UNSIGNED16, r, 150, "%", low=100, high=1000,
                doc="a WAS rate above this share of the max angle rate is implausible"),
            Var("Valve dead time", UNSIGNED16, r, 50, "ms", low=10, high=500,
                doc="duty to flow, at least the valve's (rowpilot tune measures it): the "
                    "stuck check's valve model starts the flow this late"))),
    )


# --------------------------------------------------------------------------- EDS, docs


def _sub_lines(key: str, v: Var, pdo: bool) -> list[str]:
    out = [f"[{key}]", f"ParameterName={v.name}", "ObjectType=0x7",
           f"DataType=0x{v.dtype:04X}", f"AccessType={v.access}"]
    if v.dtype == VISIBLE_STRING:
        out.append(f"DefaultValue={v.default}")
    else:
        out.append(f"DefaultValue=0x{int(v.default) & 0xFFFFFFFF:X}"
                   if isinstance(v.default, int) and int(v.default) >= 0
                   else f"DefaultValue={v.default}")
    if v.low is not None:
        out.append(f"LowLimit={v.low}")
    if v.high is not None:
        out.append(f"HighLimit={v.high}")
    out.append(f"PDOMapping={1 if pdo else 0}")
    return [*out, ""]


def eds_text(node_id: int = DEFAULT_NODE_ID) -> str:
    """The EDS (CiA 306) of the contract."""
    objs = objects(node_id)
    mandatory = [o for o in objs if o.index in (0x1000, 0x1001, 0x1018)]
    optional = [o for o in objs if o.index < 0x2000 and o not in mandatory]
    manuf = [o for o in objs if o.index >= 0x2000]
    lines = [
        "[FileInfo]", "FileName=rowpilot_vcu.eds", "FileVersion=1", "FileRevision=0",
        "EDSVersion=4.0", "Description=rowpilot steering VCU (generated by "
        "firmware_bridge/contract.py; do not edit)", "CreatedBy=rowpilot", "",
        "[DeviceInfo]", "VendorName=rowpilot", f"VendorNumber=0x{VENDOR_ID:08X}",
        "ProductName=rowpilot steering VCU", f"ProductNumber=0x{PRODUCT_CODE:08X}",
        f"RevisionNumber=0x{REVISION:08X}", "OrderCode=RP-VCU-1", "BaudRate_125=1",
        "BaudRate_250=1", "BaudRate_500=1", "BaudRate_1000=1", "SimpleBootUpMaster=0",
        "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
        "GroupMessaging=0", "NrOfRXPDO=1", "NrOfTXPDO=2", "LSS_Supported=0", "",
        "[DummyUsage]", "Dummy0001=0", "Dummy0002=0", "Dummy0003=0", "Dummy0004=0",
        "Dummy0005=0", "Dummy0006=0", "Dummy0007=0", "",
    ]
    for section, group in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manuf)):
        lines.append(f"[{section}]")
        lines.append(f"SupportedObjects={len(group)}")
        lines += [f"{k + 1}=0x{o.index:04X}" for k, o in enumerate(group)]
        lines.append("")
        for o in group:
            key = f"{o.index:04X}"
            if o.var is not None:
                lines += _sub_lines(key, o.var, o.var.pdo)
                continue
            lines += [f"[{key}]", f"ParameterName={o.name}",
                      f"ObjectType={'0x8' if o.array else '0x9'}", f"SubNumber={len(o.subs) + 1}",
                      ""]
            lines += [f"[{key}sub0]", "ParameterName=Number of entries", "ObjectType=0x7",
                      "DataType=0x0005", "AccessType=ro", f"DefaultValue={len(o.subs)}",
                      "PDOMapping=0", ""]
            for i, v in enumerate(o.subs, start=1):
                lines += _sub_lines(f"{key}sub{i}", v, v.pdo)
    return "\n".join(lines).rstrip() + "\n"


def doc_text() -> str:
    """The reference page (markdown)."""
    out = ["# Steering VCU: the CANopen contract", "",
           "Generated by `python -m firmware_bridge.contract` from "
           "`firmware_bridge/contract.py`; the EDS is `firmware_bridge/rowpilot_vcu.eds`. "
           "Do not edit this page by hand.", "",
           "## Identity", "",
           f"Vendor 0x{VENDOR_ID:08X}, product 0x{PRODUCT_CODE:08X}, revision "
           f"0x{REVISION:08X}. The host refuses another vendor, product or major revision. "
           f"VCU node id {DEFAULT_NODE_ID:#04x} by default, host node id {HOST_NODE_ID:#04x}.",
           "", "## Messages", "",
           "| COB-ID | dir | content | rate |", "|---|---|---|---|",
           "| 0x000 | host to VCU | NMT (start, pre-operational, reset) | bring-up |",
           f"| 0x{RPDO1_BASE:03X} + id | host to VCU | RPDO1: target angle (i16, 0.01 deg), "
           "control word (u16) | every tick (5 Hz) |",
           f"| 0x{TPDO1_BASE:03X} + id | VCU to host | TPDO1: status word, actual angle "
           "(0.01 deg), PWM duty (0.01 %), fault code | 0x1800:5 (20 ms) |",
           f"| 0x{TPDO2_BASE:03X} + id | VCU to host | TPDO2: WAS raw counts, steering "
           "torque (0.01 N m), host command age (ms), digital inputs | 0x1801:5 (20 ms) |",
           f"| 0x{HEARTBEAT_BASE:03X} + {HOST_NODE_ID} | host to VCU | host heartbeat (one "
           f"byte, 0x{NMT_OPERATIONAL:02X}), sent from the host's loop | every tick |",
           f"| 0x{HEARTBEAT_BASE:03X} + id | VCU to host | VCU heartbeat (0x00 boot-up, 0x7F "
           "pre-operational, 0x05 operational) | 0x1017 (20 ms) |",
           f"| 0x{EMCY_BASE:03X} + id | VCU to host | EMCY: fault code, error register | on "
           "every fault and when faults clear (0x0000) |", "",
           "## States", "",
           "BOOT (not operational, or not configured, or the wheel-angle sensor invalid) -> "
           "READY -> ENGAGED on a rising edge of the engage bit between two consecutive valid "
           "commands (the previous valid command had the engage bit clear), with a live host, "
           "a valid sensor, the parameters configured and no operator torque or override. "
           "The VCU stays ENGAGED only while the host keeps sending valid commands with the "
           "engage bit set. ENGAGED -> READY when the operator overrides (EMCY 0xFF20) or on "
           "any command with the engage bit clear (and the right length), whatever its "
           "counter: disengaging is always accepted. Any latching fault -> FAULT with the "
           "valve neutral. Outside ENGAGED the valve is always neutral.", "",
           "FAULT is left only on a rising edge of the fault reset bit (control word bit 1) "
           "in a valid command, once the cause is gone (host alive, wheel-angle sensor valid "
           "and in range, configured), and always to READY, never straight to ENGAGED (a new "
           "engage edge is needed); the VCU sends EMCY 0x0000 (error reset). An engage edge "
           "does not leave FAULT. FAULT survives NMT state changes (pre-operational at the "
           "host's bring-up, stopped) and an NMT reset communication (0x82, which any "
           "master may broadcast): only a reset node (0x81) or a power cycle clears it. READY "
           "and ENGAGED drop to BOOT when the VCU is not operational (the valve neutral).", "",
           "## Commands and the sequence counter", "",
           "A valid command is an RPDO1 of 4 bytes, received while operational, whose "
           "sequence counter (control word bits 8-15) is the previous frame's + 1 (mod 256), "
           "or the first frame since boot, with a target within the limits. A frame whose "
           "counter is not + 1 (repeated, skipped, or a stranger's) within 0x2500:1 ms of "
           "the previous command frame means two nodes are commanding the VCU: a sequence "
           "error, in any state (valve neutral, EMCY 0xFF03, FAULT). After a silence of "
           "0x2500:1 ms such a frame is not valid (it gives no engage or reset edge) but "
           "resynchronises: the next frame with its counter + 1 is valid again (a restarted "
           "host may count from anywhere); the edges then need two new valid frames. The "
           "status word's bits 8-15 echo the counter of the last valid command. No valid "
           "command for 0x2500:1 ms, or no live host heartbeat for the consumer time in "
           "0x1016:1, while engaged: valve neutral, EMCY, FAULT. Frames the VCU rejects are "
           "counted (firmware `rejected`).", "",
           f"The host takes an engage as confirmed only when, within {ENGAGE_CONFIRM_TICKS} "
           "host ticks of sending the engage edge, the VCU's status says ENGAGED and echoes "
           "the host's own counter (status word bits 8-15); otherwise it treats the engage as "
           "failed.", "",
           "## The VCU's guard on its host", "",
           f"Host heartbeat: only a frame of exactly one byte 0x{NMT_OPERATIONAL:02X} "
           "(operational) is a live host. Any other payload (0x04 stopped, 0x7F "
           "pre-operational, 0x00 boot-up, empty, longer) means the host is not live, at "
           "once: while engaged that is a host heartbeat fault (EMCY 0x8130).", "",
           "SDO writes: every write to supervision or communication objects (0x1016, "
           "0x1017, 0x1400-0x1A01, 0x2200, 0x2300, 0x2400, 0x2500, 0x2600) is refused with abort "
           "0x08000022 while ENGAGED and while operational: parameters change only in a "
           "configuration phase (pre-operational, the VCU in BOOT). The consumer heartbeat "
           "0x1016:1 is always bounded: the host "
           f"node id must be {HOST_NODE_ID:#04x} (else abort 0x06090030) and the timeout "
           f"{HOST_TIMEOUT_MIN_MS}..{HOST_TIMEOUT_MAX_MS} ms (else 0x06090032 too low or "
           "0x06090031 too high). The PDOs are static: a write of another value than the "
           "EDS default to a PDO's COB-ID, transmission type or inhibit time (0x1400:1-2, "
           "0x1800:1-3, 0x1801:1-3) or its mapping (0x1600, 0x1A00, 0x1A01) is refused with "
           "abort 0x06010002; the event timers (0x1800:5, 0x1801:5) are the host's.", "",
           "## Valve test (open loop)", "",
           "For identifying the valve (`rowpilot tune`) the host may drive the duty itself. "
           f"An engage edge with the valve test bit (control word bit 2, 0x{VALVE_TEST_BIT:04X}) "
           "set engages in valve test: every valid command's first field (0x2000) is then a "
           "PWM duty in 0.01 % (signed, positive steers left) instead of a target angle, and "
           "the VCU applies it as it comes (no position loop, no minimum PWM). A duty beyond "
           "the maximum PWM (0x2300:4) is refused like a target beyond the limits (0xFF02). "
           "Everything else is as when steering: the same engage conditions, host heartbeat, "
           "command timeout, sequence counter, wheel-angle sensor checks, torque override, "
           "direction selector, and FAULT with the valve neutral. Besides: the test runs only "
           "while the operator holds the engage switch (released: READY, valve neutral); a "
           "duty that drives the wheel further out beyond the test angle limit (0x2600:1) is "
           "not applied (neutral); a valid command whose test bit differs from the one it "
           "engaged with ends the engagement (READY, valve neutral): a test never turns "
           "into steering or back without a new engage edge; the stuck-sensor check counts "
           "hard driving from the test stuck duty (0x2600:2). The inner loop runs at "
           f"{INNER_LOOP_HZ} Hz; status frames leave from its steps and a command acts at "
           "the first step after it arrives: the host times a duty step on that grid.", "",
           "## Digital inputs", "",
           "TPDO2's fourth word (object 0x2107) carries the tractor's direction selector "
           f"(forward/reverse shuttle): bit 0 ({int(Input.FORWARD)}) forward selected, bit 1 "
           f"({int(Input.REVERSE)}) reverse selected; both or neither: unknown. The VCU "
           "engages only while it reads forward and leaves ENGAGED for READY (EMCY 0xFF30) "
           "when it does not, whatever the host commands.", "",
           "## Faults (EMCY codes)", "", "| code | name | latches | meaning |",
           "|---|---|---|---|"]
    for f in Fault:
        if f is Fault.NONE:
            continue
        out.append(f"| 0x{int(f):04X} | {f.name} | {'yes' if f in LATCHING else 'no'} | "
                   f"{FAULT_TEXT[f]} |")
    out += ["", "## Object dictionary", "",
            "| index | sub | name | type | access | default | unit | notes |",
            "|---|---|---|---|---|---|---|---|"]
    for o in objects():
        rows = [(0, o.var)] if o.var is not None else list(enumerate(o.subs, start=1))
        for sub, v in rows:
            d = f"0x{v.default:X}" if isinstance(v.default, int) and v.default > 255 \
                else str(v.default)
            rng = "" if v.low is None and v.high is None else f" range {v.low}..{v.high}"
            pdo = " PDO" if v.pdo else ""
            out.append(f"| 0x{o.index:04X} | {sub} | {v.name} | {TYPE_NAME[v.dtype]} | "
                       f"{v.access}{pdo} | {d} | {v.unit} | {v.doc}{rng} |")
    out += ["", "## Status word", "",
            "| bits | meaning |", "|---|---|", "| 0-1 | state: 0 BOOT, 1 READY, 2 ENGAGED, "
            "3 FAULT |"]
    for b in StatusBit:
        out.append(f"| {b.value.bit_length() - 1} | {b.name} |")
    out += ["| 8-15 | counter of the last valid command |", "",
            "## Control word", "", "| bits | meaning |", "|---|---|",
            f"| 0 | engage request (0x{ENGAGE_BIT:04X}) |",
            f"| 1 | fault reset (0x{FAULT_RESET_BIT:04X}): a rising edge leaves FAULT to READY |",
            f"| 2 | valve test (0x{VALVE_TEST_BIT:04X}): the first field is a PWM duty "
            "(0.01 %), open loop |",
            "| 8-15 | sequence counter, + 1 every command |", ""]
    return "\n".join(out)


#: the shipped EDS parsed, pickled, by (node id, the file's bytes): a parse takes ~6 ms
#: (the simulator's host driver parses it again at every open), a copy from the pickle
#: under a tenth of that (our own pickle, made in this process), each caller getting a
#: dictionary of its own
_OD_PICKLES: dict[tuple[int, bytes], bytes] = {}


def load_od(node_id: int = DEFAULT_NODE_ID) -> canopen.ObjectDictionary:
    """The object dictionary from the shipped EDS (a new one at every call: the same
    objects as canopen's parse of the file, which is parsed again when it changes)."""
    import canopen

    key = (node_id, EDS_PATH.read_bytes())
    blob = _OD_PICKLES.get(key)
    if blob is None:
        od = canopen.import_od(str(EDS_PATH), node_id)
        _OD_PICKLES[key] = pickle.dumps(od)
        return od
    parsed: canopen.ObjectDictionary = pickle.loads(blob)
    return parsed


def status_word(state: State, bits: StatusBit | int, seq: int) -> int:
    return (int(state) & 0x3) | (int(bits) & 0xFC) | ((seq & 0xFF) << 8)


#: the status word: the state in bits 0-1, StatusBit flags in bits 2-7, the echoed
#: sequence counter in bits 8-15
STATUS_STATE_MASK, STATUS_BITS_MASK, STATUS_ECHO_SHIFT = 0x3, 0xFC, 8


def decode_status(word: int) -> tuple[State, StatusBit, int]:
    return (State(word & STATUS_STATE_MASK), StatusBit(word & STATUS_BITS_MASK),
            (word >> STATUS_ECHO_SHIFT) & 0xFF)


def control_word(engage: bool, seq: int, fault_reset: bool = False,
                 valve_test: bool = False) -> int:
    return ((ENGAGE_BIT if engage else 0) | (FAULT_RESET_BIT if fault_reset else 0)
            | (VALVE_TEST_BIT if valve_test else 0) | ((seq & 0xFF) << 8))


def decode_control(word: int) -> tuple[bool, int, bool]:
    """(engage, sequence counter, fault reset) of a control word."""
    return bool(word & ENGAGE_BIT), (word >> 8) & 0xFF, bool(word & FAULT_RESET_BIT)


def is_valve_test(word: int) -> bool:
    """The control word asks for the valve test (open loop, the first field a duty)."""
    return bool(word & VALVE_TEST_BIT)


def main() -> None:
    EDS_PATH.write_text(eds_text())
    DOC_PATH.parent.mkdir(exist_ok=True)
    DOC_PATH.write_text(doc_text())
    print(f"wrote {EDS_PATH} and {DOC_PATH}")


if __name__ == "__main__":
    main()
