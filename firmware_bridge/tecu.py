"""A simulated steer-ready tractor's steering controller (TECU class 3), on ISOBUS.

It behaves as the tractor does, not as this host would like: it claims its own
address, steers only once the operator has armed it (the tractor's own
auto-steer switch: steering readiness) and while the guidance system says
"intended to steer" with a fresh command; it follows the commanded curvature
with its own dead time and wheel rate limit; and it exits, with its reason
code in the Guidance Machine Info, on an operator override, a command
timeout, a speed outside its window, an invalid command or a second guidance
system. An exit holds until the guidance system sends "not intended to steer"
and the cause is gone; after power-up and after every exit it steers again only
on "intended" after a "not intended" (it asks for that reset with the machine
info's request reset command status), so a rebooted controller never resumes
on its own. It sends the machine info and the wheel-based and
machine selected speeds every 100 ms from its own loop (:meth:`SimTecu.step`,
called at ``INNER_LOOP_HZ``), so a hung loop goes silent.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable
from dataclasses import dataclass

from drivers.clock import NS_PER_S
from firmware_bridge import isobus as J

log = logging.getLogger("rowpilot.tecu")

INNER_LOOP_HZ = 100
TECU_COMMAND_TIMEOUT_S = 0.25  # no Guidance System Command this long: exit 5
#: a second guidance system's command within this long of ours: exit 25
ALTERNATE_GUIDANCE_WINDOW_S = 0.5
TECU_NAME = J.Name(identity_number=0x7EC, manufacturer_code=0x3FF, function=0x82,
                   device_class=0x00, industry_group=2)


@dataclass(frozen=True)
class TecuParams:
    """The tractor's steering: geometry, its own limits and speed window."""

    wheelbase_m: float = 2.8
    steered_front: bool = True
    max_angle_deg: float = 37.0
    max_rate_deg_s: float = 32.0
    dead_time_s: float = 0.08  # command to the start of wheel motion
    min_speed_mps: float = 0.3
    max_speed_mps: float = 5.5
    command_timeout_s: float = TECU_COMMAND_TIMEOUT_S


Send = Callable[[int, bytes], None]


class SimTecu:
    """The steering controller's firmware and its wheel.

    Operator and machine inputs (set by the world or by ``rowpilot tecu-sim``):
    :ivar armed: the operator armed the steering (the tractor's own switch).
    :ivar override: the operator turns the steering wheel.
    :ivar switch_pressed: the remote engage switch (reported to the guidance system).
    :ivar speed_mps: the machine's speed, negative reversing.
    :ivar forced_exit: an exit reason injected (a fault the simulation has no model of).
    """

    def __init__(self, send: Send, params: TecuParams, address: int = J.DEFAULT_TECU_ADDRESS,
                 name: J.Name = TECU_NAME) -> None:
        self._send_raw = send
        self.p = params
        self.address = address
        self.claim = J.AddressClaim(name, address, self._send)
        self.armed = True
        self.override = False
        self.switch_pressed = False
        self.speed_mps = 0.0
        self.distance_m = 0.0
        self.forced_exit: int | None = None
        #: a broken controller (fault injection): "frozen" reports steering but never
        #: moves the wheel; "wrong_sign" steers the other way; "capped_speed" sends a
        #: speed of at most 1 m/s (a forged or broken speed message)
        self.broken: str | None = None
        self.reset_seen = False  # a "not intended" since power-up or the last exit
        self.powered = True
        self.angle_deg = 0.0
        self.steering = False
        self.exit_code = J.EXIT_ALL_CLEAR
        self.limit = J.LimitStatus.NOT_LIMITED
        self.cmd: J.Command | None = None
        self.cmd_ns: int | None = None
        self.cmd_source: int | None = None
        self.other_source_ns: int | None = None  # a second guidance system's last command
        self._targets: collections.deque[tuple[int, float]] = collections.deque()
        self._target: float | None = None
        self.tractor_address = J.DEFAULT_TRACTOR_ADDRESS  # the speed messages' sender
        self._last_ns: int | None = None
        self._last_tx_ns: int | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self.on_change: Callable[[str, int], None] | None = None  # (state, exit code)

    # ----------------------------------------------------------------- bus

    def _send(self, can_id: int, data: bytes) -> None:
        if self.powered:
            self._send_raw(can_id, data)

    def boot(self, now_ns: int) -> None:
        """Power up: claim the address; steering off, exit cleared."""
        self.powered = True
        self.steering = False
        self.exit_code = J.EXIT_ALL_CLEAR
        self.reset_seen = False
        self.cmd = self.cmd_ns = None
        self._targets.clear()
        self._target = None
        self.claim.start(now_ns)

    def power_off(self) -> None:
        """No frames at all; the wheel stays where it is."""
        self.powered = False
        self.steering = False

    def on_frame(self, can_id: int, data: bytes, extended: bool, now_ns: int) -> None:
        """Every frame heard on the bus (a garbled one is counted and dropped)."""
        if not self.powered or not extended:
            return
        fid = J.parse_id(can_id)
        try:
            if fid.pgn == J.PGN_ADDRESS_CLAIMED:
                self.claim.on_claim(fid.source, data)
            elif fid.pgn == J.PGN_REQUEST and fid.destination in (J.GLOBAL_ADDRESS,
                                                                  self.address):
                pgn = J.request_pgn(data)
                if pgn is not None:
                    self.claim.on_request(pgn, fid.destination)
            elif fid.pgn == J.PGN_GUIDANCE_SYSTEM_COMMAND and fid.destination in (
                    J.GLOBAL_ADDRESS, self.address):
                self._on_command(fid.source, J.decode_command(data), now_ns)
        except ValueError:
            self.counters["rejected:garbled"] += 1

    def _on_command(self, source: int, cmd: J.Command, now_ns: int) -> None:
        if self.cmd_source is not None and source != self.cmd_source and self.cmd_ns is not None \
                and now_ns - self.cmd_ns < ALTERNATE_GUIDANCE_WINDOW_S * NS_PER_S:
            self.other_source_ns = now_ns  # a second guidance system: not followed
            self.counters["alternate_guidance"] += 1
            return
        self.cmd, self.cmd_ns, self.cmd_source = cmd, now_ns, source

    # ----------------------------------------------------------------- the loop

    def _condition(self, now_ns: int) -> int:
        """The exit reason the machine's state gives now (0: none)."""
        if self.forced_exit is not None:
            return self.forced_exit
        if self.override:
            return 3
        if self.other_source_ns is not None and \
                now_ns - self.other_source_ns < ALTERNATE_GUIDANCE_WINDOW_S * NS_PER_S:
            return 25
        return J.EXIT_ALL_CLEAR

    def _fresh_command(self, now_ns: int) -> bool:
        return self.cmd_ns is not None and \
            now_ns - self.cmd_ns <= self.p.command_timeout_s * NS_PER_S

    def step(self, now_ns: int) -> None:
        """One inner-loop step: supervise, move the wheel, send every 100 ms."""
        dt = 0.0 if self._last_ns is None else (now_ns - self._last_ns) / NS_PER_S
        self._last_ns = now_ns
        self.distance_m += abs(self.speed_mps) * dt
        if not self.powered:
            return
        was = (self.steering, self.exit_code)
        self._supervise(now_ns)
        self._move(now_ns, dt)
        if (self.steering, self.exit_code) != was and self.on_change is not None:
            self.on_change("ENGAGED" if self.steering else "READY", self.exit_code)
        if self.claim.may_send(now_ns) and (
                self._last_tx_ns is None
                or now_ns - self._last_tx_ns >= J.GUIDANCE_PERIOD_S * NS_PER_S - 1000):
            self._last_tx_ns = now_ns
            self._transmit()

    def _supervise(self, now_ns: int) -> None:
        cmd = self.cmd
        intended = cmd is not None and cmd.status is J.CommandStatus.INTENDED
        fresh = self._fresh_command(now_ns)
        cond = self._condition(now_ns)
        speed = self.speed_mps
        if not self.armed:
            self.steering = False
            self.reset_seen = False  # armed again: a reset before it steers
            self.exit_code = cond
            return
        if self.steering:
            code = cond
            if not fresh:
                code = 5
            elif not intended:
                self.steering = False  # the guidance system let go: no exit
                self.reset_seen = True
                return
            elif cmd is None or cmd.curvature_km is None:
                code = 6
            elif speed < self.p.min_speed_mps:
                code = 23
            elif speed > self.p.max_speed_mps:
                code = 24
            if code:
                self.steering = False
                self.reset_seen = False
                self.exit_code = code
                self.counters[f"exit:{code}"] += 1
            return
        if fresh and not intended:
            self.exit_code = cond  # the reset: a held exit goes once its cause has
            self.reset_seen = True
        if fresh and intended and self.reset_seen and self.exit_code == J.EXIT_ALL_CLEAR \
                and cond == 0:
            if cmd is None or cmd.curvature_km is None:
                self.exit_code = 6
            elif speed < self.p.min_speed_mps:
                self.exit_code = 23
            elif speed > self.p.max_speed_mps:
                self.exit_code = 24
            else:
                self.steering = True
        elif cond:
            self.exit_code = cond

    def _move(self, now_ns: int, dt: float) -> None:
        lim = J.LimitStatus.NOT_LIMITED
        if self.steering and self.cmd is not None and self.cmd.curvature_km is not None:
            want = J.wheel_angle_from_curvature(self.cmd.curvature_km, self.p.wheelbase_m,
                                                self.p.steered_front)
            if self.broken == "wrong_sign":
                want = -want
            if want > self.p.max_angle_deg:
                want, lim = self.p.max_angle_deg, J.LimitStatus.LIMITED_HIGH
            elif want < -self.p.max_angle_deg:
                want, lim = -self.p.max_angle_deg, J.LimitStatus.LIMITED_LOW
            self._targets.append((now_ns, want))
        else:
            self._targets.clear()
        self.limit = lim
        due = now_ns - int(self.p.dead_time_s * NS_PER_S)
        target: float | None = None
        while self._targets and self._targets[0][0] <= due:
            target = self._targets.popleft()[1]
        if target is not None:
            self._target = target
        if self.steering and self._target is not None and self.broken != "frozen":
            step = self.p.max_rate_deg_s * dt
            err = self._target - self.angle_deg
            self.angle_deg += max(-step, min(step, err))

    def machine_info(self) -> J.MachineInfo:
        curv = J.curvature_from_wheel_angle(self.angle_deg, self.p.wheelbase_m,
                                            self.p.steered_front)
        on, off = J.TwoBit.ON, J.TwoBit.OFF
        return J.MachineInfo(
            curvature_km=curv, lockout=off, readiness=on if self.armed else off,
            input_position=on, reset_request=off if self.reset_seen or self.steering else on,
            limit=self.limit, exit_code=self.exit_code,
            engage_switch=on if self.switch_pressed else off)

    def _transmit(self) -> None:
        a = self.address
        self._send(J.can_id(J.GUIDANCE_PRIORITY, J.PGN_GUIDANCE_MACHINE_INFO, a),
                   J.encode_machine_info(self.machine_info()))
        d = J.Direction.REVERSE if self.speed_mps < 0 else J.Direction.FORWARD
        # (the tractor's own ECU sends the speeds; simulated here, from its address)
        t = self.tractor_address
        v = self.speed_mps
        if self.broken == "capped_speed":
            v = max(-1.0, min(1.0, v))
        self._send(J.can_id(J.SPEED_PRIORITY, J.PGN_WHEEL_BASED_SPEED, t),
                   J.encode_speed(v, d, self.distance_m))
        self._send(J.can_id(J.SPEED_PRIORITY, J.PGN_MACHINE_SELECTED_SPEED, t),
                   J.encode_speed(v, d, self.distance_m))
