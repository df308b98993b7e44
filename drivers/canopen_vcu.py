"""The steering VCU over CANopen: canopen ``RemoteNode`` on a python-can bus.

Bring-up: wait for the VCU's heartbeat, check its identity against the EDS,
push limits, gains, WAS calibration and supervision times by SDO and read
each back, set the VCU's consumer heartbeat for this host, start the node.
Each tick the loop calls :meth:`send` (the command RPDO) and
:meth:`send_heartbeat` (this host's heartbeat); nothing is sent from a timer,
so a hung host goes silent and the VCU neutralises the valve. The VCU's own
heartbeat is monitored here (canopen has no consumer) and its EMCY frames
are decoded into named faults. A VCU that reboots (boot-up heartbeat) is
configured again before it is reported ready; on a real bus that runs on a
helper thread (SDO round trips take milliseconds to seconds), so the loop
only ever does bounded work: until it is done the VCU reads as BOOT.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import canopen

from drivers.base import SteeringVCU
from drivers.clock import Clock
from drivers.errors import (
    CommandRejected,
    DriverConnectError,
    DriverProtocolError,
    DriverTimeoutError,
)
from drivers.frozen import build
from drivers.samples import Direction, SteeringCommand, VcuState, VcuStatus
from drivers.settings import CanopenVcuSettings, WasCalibration
from firmware_bridge import contract as C
from firmware_bridge.transport import SyncNetwork, open_bus, threaded_network

log = logging.getLogger("rowpilot.vcu")

BOOT_WAIT_S = 2.0  # how long bring-up waits for the VCU's first heartbeat
#: a VCU heartbeat saying "not operational" is believed for this long, whatever other
#: heartbeats say in between (a second node may send "operational" ones)
NOT_OPERATIONAL_HOLD_S = 0.1  # five of its heartbeat periods (20 ms)
#: the engage switch is reported only once its bit has held this long over the VCU's
#: status frames: one forged frame between two real ones is no press nor release
SWITCH_STABLE_S = 0.06
SWITCH_STABLE_FRAMES = 3  # ... and over this many of its frames in a row
#: more status frames than the VCU's period allows, between two reads: a second sender
STATUS_RATE_FACTOR = 1.5
STATUS_RATE_SLACK_FRAMES = 2
#: a VCU that stays pre-operational outside this host's configuration is configured
#: (and started) again, at most this often
RESTART_PREOP_MIN_INTERVAL_S = 1.0
#: the status a read reports is the worst of the VCU's frames over this window (one
#: host tick): a forged frame after a real one cannot hide what the real one said
STATUS_WORST_WINDOW_S = 0.2
_WORST_WINDOW_NS = int(STATUS_WORST_WINDOW_S * 1e9)
WORST_KEEP_FRAMES = 64  # frames kept for it (at the shortest status period, 5 ms)
#: how bad a reported state is: over the window the worst frame wins
_STATE_RANK = {C.State.ENGAGED: 0, C.State.READY: 1, C.State.BOOT: 2, C.State.FAULT: 3}
BOOT_POLL_S = 0.005
#: the status frames' decoding, once (the receive path runs at the frames' rate)
_TPDO1_SIZE, _TPDO1_UNPACK = C.TPDO1.size, C.TPDO1.unpack
_TPDO2_SIZE, _TPDO2_UNPACK = C.TPDO2.size, C.TPDO2.unpack
_STATE_MASK = C.STATUS_STATE_MASK
_STATES = tuple(C.State(v) for v in range(_STATE_MASK + 1))  # by the status word's state bits
_VCU_STATES = tuple(VcuState(int(s)) for s in _STATES)  # VcuState(int(state)), by state
_ENGAGE_SWITCH = int(C.StatusBit.ENGAGE_SWITCH)
_HOST_ALIVE = int(C.StatusBit.HOST_ALIVE)
_OVERRIDE = int(C.StatusBit.OVERRIDE)
_VALVE_READY = int(C.StatusBit.VALVE_READY)
_WAS_VALID = int(C.StatusBit.WAS_VALID)
_FORWARD, _REVERSE = int(C.Input.FORWARD), int(C.Input.REVERSE)
#: the members _status names, looked up once (an enum member's lookup runs Python code)
_V_BOOT, _V_FAULT, _V_OFFLINE = VcuState.BOOT, VcuState.FAULT, VcuState.OFFLINE
_D_FORWARD, _D_REVERSE, _D_UNKNOWN = Direction.FORWARD, Direction.REVERSE, Direction.UNKNOWN
HEARTBEAT_SIZE = 1  # bytes: the NMT state (CiA 301); another length is refused
EMCY_KEEP = 32  # EMCY frames remembered for the status and the log


@dataclass(frozen=True)
class Emcy:
    t_rx_ns: int
    code: int
    register: int

    @property
    def name(self) -> str:
        return C.fault_name(self.code)


def _worst_of(latest: tuple[C.State, bool, bool, int],
              frames: list[tuple[int, C.State, bool, bool, int]]
              ) -> tuple[C.State, bool, bool, int]:
    """(state, host alive, override, fault) of the newest status frame, made as bad as
    the worst of ``frames`` (t_ns, state, host alive, override, fault) says."""
    state, alive, override, fault = latest
    for _t, st, al, ov, fa in frames:
        if _STATE_RANK[st] > _STATE_RANK[state]:
            state = st
        alive, override, fault = alive and al, override or ov, fault or fa
    return state, alive, override, fault


def _since(frames: collections.deque[Any], t_ns: int) -> list[Any]:
    """The frames (t_ns first) stamped at ``t_ns`` or later, oldest first: what
    ``[f for f in frames if f[0] >= t_ns]`` gives, from the newest back to the first
    older one (the frames are appended in time order: each is stamped under the lock,
    on a clock that never steps back)."""
    out = []
    for f in reversed(frames):
        if f[0] < t_ns:
            break
        out.append(f)
    out.reverse()
    return out


def parameter_writes(s: CanopenVcuSettings, was: WasCalibration | None
                     ) -> list[tuple[int, int, int, str]]:
    """(index, sub, raw value, name) of everything pushed at bring-up."""
    L, G = s.limits, s.gains
    out = [
        (0x2200, 1, round(L.max_angle_deg * C.CENTI), "max wheel angle"),
        (0x2200, 2, round(L.max_angle_rate_deg_s * C.CENTI), "max wheel angle rate"),
        (0x2300, 1, round(G.kp_pct_per_deg * C.CENTI), "P gain"),
        (0x2300, 2, round(G.ki_pct_per_deg_s * C.CENTI), "I gain"),
        (0x2300, 3, round(G.min_pwm_pct * C.CENTI), "minimum PWM"),
        (0x2300, 4, round(G.max_pwm_pct * C.CENTI), "maximum PWM"),
        (0x2300, 5, round(G.deadband_deg * C.CENTI), "deadband"),
        (0x2500, 1, int(s.host_timeout_ms), "command timeout"),
        (0x1016, 1, (C.HOST_NODE_ID << 16) | int(s.host_timeout_ms), "host heartbeat consumer"),
        (0x1800, 5, int(s.status_period_ms), "TPDO1 period"),
        (0x1801, 5, int(s.status_period_ms), "TPDO2 period"),
    ]
    if G.valve_dead_time_ms is not None:
        out.append((0x2500, 7, int(G.valve_dead_time_ms), "valve dead time"))
    if was is not None:
        out += [
            (0x2400, 1, round(was.counts_per_deg * C.MILLI), "WAS counts per degree"),
            (0x2400, 2, round(was.zero_counts * C.CENTI), "WAS zero offset"),
            (0x2400, 3, round(was.ackermann_gain * C.ACKERMANN_SCALE), "Ackermann correction"),
            (0x2400, 4, int(was.min_counts), "WAS minimum counts"),
            (0x2400, 5, int(was.max_counts), "WAS maximum counts"),
        ]
    return out


class CanopenVcu(SteeringVCU):
    """The production VCU driver.

    ``context.network_factory`` (optional) builds the canopen network for the
    bus settings; the simulator passes one that delivers frames
    synchronously. ``context.extras['was_calibration']`` is pushed to the VCU.
    """

    settings: CanopenVcuSettings

    def __init__(self, settings: CanopenVcuSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self.network: canopen.Network | None = None
        self.node: canopen.RemoteNode | None = None
        self._lock = threading.Lock()
        self._hb_ns: int | None = None
        self._hb_state: int | None = None
        self._tpdo1: tuple[int, int, int, int] | None = None  # status, angle, pwm, fault
        self._tpdo2: tuple[int, int, int, int] | None = None  # counts, torque, age, inputs
        self._tpdo_ns: int | None = None
        self._seq = 0
        self.emcy: list[Emcy] = []
        self.bootups = 0
        self._needs_config = False
        self._config_thread: threading.Thread | None = None
        self._foreign = 0  # foreign command frames since the last status read
        self._not_op_ns: int | None = None  # the last "not operational" VCU heartbeat
        self._switch: bool | None = None  # the switch bit of the last status frame
        self._switch_since_ns = 0  # since when the status frames have carried it
        self._switch_frames = 0  # ... in how many frames in a row
        # the worst of the status frames since the last read (a forged frame after a
        # real one cannot hide what the real one said): state, and the bits that are
        # bad news when absent (host alive) or present (override)
        self._recent: collections.deque[tuple[int, C.State, bool, bool, int]] = \
            collections.deque(maxlen=WORST_KEEP_FRAMES)  # (t, state, alive, override, fault)
        self._recent_inputs: collections.deque[tuple[int, int]] = collections.deque(
            maxlen=WORST_KEEP_FRAMES)  # (t, TPDO2 inputs)
        self._frames = 0  # status frames since the last read
        self._last_read_ns: int | None = None
        self._last_config_ns: int | None = None
        self._boot_generation = 0  # boot-ups seen: a configuration is for one of them
        self._last_seq = 0  # the counter of this host's last command
        self.configured_values: dict[tuple[int, int], int] = {}

    # ----------------------------------------------------------------- bring-up

    def _make_network(self) -> canopen.Network:
        factory = getattr(self.context, "network_factory", None)
        b = self.settings.bus
        if factory is not None:
            net: canopen.Network = factory(b)
            return net
        try:
            bus = open_bus(b.interface, b.channel, b.bitrate)
        except Exception as exc:
            raise DriverConnectError(f"vcu: cannot open CAN {b.interface}:{b.channel}: "
                                     f"{exc}") from exc
        return threaded_network(bus, self.counters)

    def _forget_the_vcu(self) -> None:
        """What the VCU said on a previous open is not what it says now: a reopened
        driver waits for a heartbeat again and reports nothing from the old frames."""
        with self._lock:
            self._hb_ns = self._hb_state = self._not_op_ns = None
            self._tpdo1 = self._tpdo2 = None
            self._tpdo_ns = self._last_read_ns = None
            self._switch, self._switch_since_ns, self._switch_frames = None, 0, 0
            self._recent.clear()
            self._recent_inputs.clear()
            self._frames = self._foreign = 0
            self._needs_config = False

    def _open(self) -> None:
        # (a failed open is closed by Device.open: a network left on the bus would hear
        # the next open's frames as another node's, and hand it each status twice)
        s = self.settings
        self._forget_the_vcu()
        self.network = self._make_network()
        od = C.load_od(s.node_id)
        self.node = canopen.RemoteNode(s.node_id, od)
        self.node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout_s
        self.network.add_node(self.node)
        # we decode EMCY ourselves; canopen's consumer raises on a short frame
        self.network.unsubscribe(C.EMCY_BASE + s.node_id, self.node.emcy.on_emcy)
        self.network.subscribe(C.HEARTBEAT_BASE + s.node_id, self._on_heartbeat)
        self.network.subscribe(C.EMCY_BASE + s.node_id, self._on_emcy)
        # this host is the only one that commands the VCU: a command frame heard on the
        # bus is someone else's (the bus does not echo our own)
        self.network.subscribe(C.RPDO1_BASE + s.node_id, self._on_foreign_command)
        # nor does it echo our heartbeat: one heard is another node's, posing as this host
        self.network.subscribe(C.HEARTBEAT_BASE + C.HOST_NODE_ID, self._on_foreign_heartbeat)
        self.node.tpdo.read(from_od=True)
        self.node.rpdo.read(from_od=True)
        # the status frames (100 Hz together with the heartbeat) are decoded here from
        # the bus, without canopen's PDO maps and heartbeat consumer in between (each
        # takes a condition and wakes its waiters per frame; nothing here waits on them)
        for n, handler in ((1, self._on_tpdo1), (2, self._on_tpdo2)):
            pdo = self.node.tpdo[n]
            if pdo.on_message in self.network.subscribers.get(pdo.cob_id, ()):
                self.network.unsubscribe(pdo.cob_id, pdo.on_message)
            self.network.subscribe(pdo.cob_id, handler)
        self.network.unsubscribe(C.HEARTBEAT_BASE + s.node_id, self.node.nmt.on_heartbeat)
        self._wait_for_heartbeat()
        self.configure()

    def _wait_for_heartbeat(self) -> None:
        deadline = time.monotonic() + BOOT_WAIT_S
        while self._hb_ns is None:
            if time.monotonic() > deadline:
                b = self.settings.bus
                raise DriverTimeoutError(
                    f"vcu: no heartbeat from node {self.settings.node_id:#x} on "
                    f"{b.interface}:{b.channel} within {BOOT_WAIT_S} s (is it powered, is the "
                    "bus up at the right bitrate, is the node id right?)")
            self.clock.sleep_until(self.clock.monotonic_ns() + int(BOOT_POLL_S * 1e9))
            if isinstance(self.network, SyncNetwork):
                self.network.hub.pump()

    def configure(self) -> None:
        """Identity check, parameters pushed and read back, node started.

        :raises DriverProtocolError: another device, or a value that does not read back.
        """
        node = self.node
        assert node is not None
        with self._lock:
            generation = self._boot_generation
            self._last_config_ns = self.clock.monotonic_ns()
        try:
            node.nmt.state = "PRE-OPERATIONAL"
            ident = {sub: int(node.sdo[0x1018][sub].raw) for sub in (1, 2, 3)}
            want = {1: C.VENDOR_ID, 2: C.PRODUCT_CODE}
            for sub, v in want.items():
                if ident[sub] != v:
                    raise DriverProtocolError(
                        f"vcu: identity 0x1018:{sub} is 0x{ident[sub]:08X}, the EDS says "
                        f"0x{v:08X}: not a rowpilot VCU")
            if ident[3] >> 16 != C.REVISION >> 16:
                raise DriverProtocolError(f"vcu: revision 0x{ident[3]:08X} is not "
                                          f"{C.REVISION >> 16}.x")
            was = self._was_calibration()
            for index, sub, value, name in parameter_writes(self.settings, was):
                var = node.sdo[index][sub] if sub else node.sdo[index]
                var.raw = value
                back = int(var.raw)
                if back != value:
                    raise DriverProtocolError(f"vcu: {name} (0x{index:04X}:{sub}) reads back "
                                              f"{back}, wrote {value}")
                self.configured_values[(index, sub)] = value
            node.nmt.state = "OPERATIONAL"
        except canopen.SdoAbortedError as exc:
            raise DriverProtocolError(f"vcu: the VCU refused a parameter: {exc}") from exc
        except canopen.SdoCommunicationError as exc:
            raise DriverTimeoutError(f"vcu: SDO: {exc}") from exc
        with self._lock:  # a boot-up meanwhile needs another configuration
            if self._boot_generation == generation:
                self._needs_config = False
        log.info("vcu %#x configured", self.settings.node_id)

    def _was_calibration(self) -> WasCalibration | None:
        extras = getattr(self.context, "extras", None) or {}
        cal = extras.get("was_calibration")
        return cal if isinstance(cal, WasCalibration) else None

    def _close(self) -> None:
        net = self.network
        self.network = None
        if net is not None:
            try:
                if isinstance(net, SyncNetwork):
                    net.close()
                else:
                    net.disconnect()
            except Exception:
                log.exception("vcu: disconnect")

    # ----------------------------------------------------------------- frames in

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != HEARTBEAT_SIZE:
            self.counters["rejected:heartbeat_length"] += 1
            return
        lock = self._lock
        lock.acquire()  # (not ``with``: it costs twice as much, at the frames' rate)
        try:
            self._hb_ns = self.clock.monotonic_ns()
            state = data[0] & 0x7F
            if state == C.NMT_BOOTUP and self._hb_state is not None:
                self.bootups += 1
                self._boot_generation += 1
                self._needs_config = True
                self._tpdo1 = None
            if state != C.NMT_OPERATIONAL:
                self._not_op_ns = self._hb_ns
            self._hb_state = state
        finally:
            lock.release()

    def _on_foreign_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Another node's command on the VCU's RPDO: counted and reported in the next
        status; one with the engage bit is answered at once, from the receive thread,
        with a disengage (which the VCU takes whatever its counter), so a stranger's
        engagement lasts a frame time and the VCU's step, not a host period."""
        with self._lock:
            self._foreign += 1
            seq = self._last_seq
        self.counters["foreign_commands"] += 1
        if len(data) >= C.RPDO1.size and C.decode_control(
                int.from_bytes(bytes(data[2:4]), "little"))[0]:
            net = self.network
            if net is not None:
                try:
                    net.send_message(can_id, C.RPDO1.pack(0, C.control_word(False, seq)))
                except Exception:
                    log.exception("vcu: the disengage answering a foreign command failed")
        log.warning("vcu: a command frame from another node on 0x%03X", can_id)

    def _on_foreign_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self._foreign += 1
        self.counters["foreign_heartbeats"] += 1
        log.warning("vcu: a heartbeat posing as this host on 0x%03X", can_id)

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 3:
            self.counters["rejected:emcy_short"] += 1
            return
        code = int.from_bytes(bytes(data[0:2]), "little")
        with self._lock:
            self.emcy.append(Emcy(self.clock.monotonic_ns(), code, data[2]))
            del self.emcy[:-EMCY_KEEP]
        log.warning("vcu EMCY 0x%04X %s", code, C.fault_name(code))

    def _on_tpdo1(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != _TPDO1_SIZE:
            self.counters["rejected:tpdo_length"] += 1
            return
        word, angle, pwm, fault = _TPDO1_UNPACK(data)
        # C.decode_status, without the flag objects (the state is the enum's member)
        state = _STATES[word & _STATE_MASK]
        switch = (word & _ENGAGE_SWITCH) != 0
        host_alive = (word & _HOST_ALIVE) != 0
        override = (word & _OVERRIDE) != 0
        lock = self._lock
        lock.acquire()  # (as in _on_heartbeat)
        try:
            self._tpdo1 = (word, angle, pwm, fault)
            self._tpdo_ns = now = self.clock.monotonic_ns()
            self._seq += 1
            self._frames += 1
            if switch is not self._switch:
                self._switch, self._switch_since_ns = switch, now
                self._switch_frames = 0
            self._switch_frames += 1
            self._recent.append((now, state, host_alive, override, fault))
        finally:
            lock.release()

    def _on_tpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != _TPDO2_SIZE:
            self.counters["rejected:tpdo_length"] += 1
            return
        counts, torque, age, inputs = _TPDO2_UNPACK(data)
        lock = self._lock
        lock.acquire()  # (as in _on_heartbeat)
        try:
            self._tpdo2 = (counts, torque, age, inputs)
            self._recent_inputs.append((self.clock.monotonic_ns(), inputs & 0x3))
        finally:
            lock.release()

    # ----------------------------------------------------------------- the loop

    def _send(self, cmd: SteeringCommand) -> None:
        node = self.node
        assert node is not None
        assert self.network is not None
        data = C.RPDO1.pack(round(cmd.target_angle_deg * C.CENTI),
                            C.control_word(cmd.engage, cmd.seq, cmd.fault_reset))
        with self._lock:
            self._last_seq = cmd.seq
        self.network.send_message(node.rpdo[1].cob_id, data)

    def send_valve_test(self, duty_pct: float, seq: int, engage: bool = True) -> None:
        """One command of the contract's valve test (open loop): the duty (%, signed,
        positive steers left) with the valve test bit; the VCU engages in the test on
        an engage edge, and applies the duty only while the operator holds engage.

        :raises CommandRejected: a duty that is not finite or beyond +-100 %, or a
            counter out of range.
        """
        if not math.isfinite(duty_pct) or abs(duty_pct) > 100.0:
            self.counters["rejected:valve_test_duty"] += 1
            raise CommandRejected(f"{self.describe()}: valve test duty {duty_pct!r} %")
        if not 0 <= seq <= 255:
            raise CommandRejected(f"{self.describe()}: sequence counter {seq} out of range")
        node = self.node
        assert node is not None and self.network is not None
        data = C.RPDO1.pack(round(duty_pct * C.CENTI),
                            C.control_word(engage, seq, valve_test=True))
        with self._lock:
            self._last_seq = seq
        self.network.send_message(node.rpdo[1].cob_id, data)

    def _send_heartbeat(self) -> None:
        assert self.network is not None
        self.network.send_message(C.HEARTBEAT_BASE + C.HOST_NODE_ID,
                                  bytes([C.NMT_OPERATIONAL]))

    def _reconfigure(self) -> None:
        """Configure a rebooted VCU again: inline on the simulator's synchronous hub
        (no latency, so bounded and deterministic), else on a helper thread."""
        if isinstance(self.network, SyncNetwork):
            self._configure_logged()
            return
        t = self._config_thread
        if t is not None and t.is_alive():
            return
        self._config_thread = threading.Thread(target=self._configure_logged,
                                               name="vcu-reconfigure", daemon=True)
        self._config_thread.start()

    def _configure_logged(self) -> None:
        try:
            self.configure()
        except Exception as exc:  # retried at the next status read
            self.counters["reconfigure_failed"] += 1
            log.warning("vcu: reconfiguration after a reboot failed: %s", exc)

    def _status(self) -> VcuStatus | None:
        if self._needs_config:
            self._reconfigure()
        now = self.clock.monotonic_ns()
        with self._lock:
            hb, t1, t2, t_rx = self._hb_ns, self._tpdo1, self._tpdo2, self._tpdo_ns
            last_emcy = self.emcy[-1].code if self.emcy else 0
            hb_state = self._hb_state
            configuring = self._needs_config
            foreign, self._foreign = self._foreign, 0
            not_op = (self._not_op_ns is not None
                      and now - self._not_op_ns <= NOT_OPERATIONAL_HOLD_S * 1e9)
            switch = (self._switch if (now - self._switch_since_ns >= SWITCH_STABLE_S * 1e9
                                       and self._switch_frames >= SWITCH_STABLE_FRAMES)
                      else None)
            t_win = now - _WORST_WINDOW_NS
            recent = _since(self._recent, t_win)
            # an input word that does not say forward wins over the others of the window
            # (the newest such; None: all of them say forward)
            not_fwd = None
            for t_, i in reversed(self._recent_inputs):  # (in time order, as in _since)
                if t_ < t_win:
                    break
                if i != _FORWARD:
                    not_fwd = i
                    break
            frames, self._frames = self._frames, 0
            since = self._last_read_ns
            self._last_read_ns = now
            last_config = self._last_config_ns
        if since is not None:
            expected = (now - since) / 1e9 / (self.settings.status_period_ms / 1000.0)
            if frames > STATUS_RATE_FACTOR * expected + STATUS_RATE_SLACK_FRAMES:
                foreign += 1  # more status than the VCU sends: a second sender
                self.counters["status_rate_exceeded"] += 1
        if (hb_state == C.NMT_PREOPERATIONAL and not configuring
                and (last_config is None
                     or now - last_config > RESTART_PREOP_MIN_INTERVAL_S * 1e9)):
            # left pre-operational by someone else's NMT, or a boot-up this host missed
            self.counters["restart_preoperational"] += 1
            with self._lock:
                self._needs_config = True
            self._reconfigure()
        if hb is None:
            return None
        age = (now - hb) / 1e9
        if t1 is None or t_rx is None:
            return VcuStatus(t_rx_ns=hb, seq=self._seq, state=VcuState.BOOT,
                             actual_angle_deg=0.0, was_raw_counts=0, pwm_duty_pct=0.0,
                             fault_code=0, heartbeat_age_s=age, valve_ready=False,
                             emcy_code=last_emcy, foreign_commands=foreign)
        word, angle, pwm, fault = t1
        # C.decode_status and its bits' tests, without the flag objects
        echo = (word >> C.STATUS_ECHO_SHIFT) & 0xFF
        state, host_alive, override, fault = _worst_of(
            (_STATES[word & _STATE_MASK], (word & _HOST_ALIVE) != 0, (word & _OVERRIDE) != 0,
             fault), recent)
        vstate = _VCU_STATES[state]
        if age > self.settings.heartbeat_timeout_s:
            vstate = _V_OFFLINE
        elif (hb_state != C.NMT_OPERATIONAL or not_op or configuring) \
                and vstate is not _V_FAULT:
            vstate = _V_BOOT  # a VCU that is not operational, or says so now and then
        counts = t2[0] if t2 is not None else 0
        inputs = (not_fwd if not_fwd is not None else t2[3] & 0x3 if t2 is not None else 0)
        fwd, rev = (inputs & _FORWARD) != 0, (inputs & _REVERSE) != 0
        direction = (_D_FORWARD if fwd and not rev else
                     _D_REVERSE if rev and not fwd else _D_UNKNOWN)
        # (built without the frozen dataclass's per-field __setattr__: the same object)
        return build(
            VcuStatus,
            t_rx_ns=t_rx, seq=self._seq, state=vstate, actual_angle_deg=angle / C.CENTI,
            was_raw_counts=counts, pwm_duty_pct=pwm / C.CENTI, fault_code=fault,
            heartbeat_age_s=age, valve_ready=(word & _VALVE_READY) != 0,
            override=override,
            engage_switch=switch, emcy_code=last_emcy,
            echo_seq=echo, host_alive=host_alive,
            direction=direction, foreign_commands=foreign)

    def was_valid(self) -> bool:
        """The VCU's own verdict on its wheel-angle sensor (status bit 6)."""
        with self._lock:
            t1 = self._tpdo1
        return t1 is not None and (t1[0] & _WAS_VALID) != 0  # (status bit, as an int)

    def torque_nm(self) -> float:
        with self._lock:
            t2 = self._tpdo2
        return t2[1] / C.CENTI if t2 is not None else 0.0
