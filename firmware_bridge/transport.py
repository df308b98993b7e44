"""CAN buses and canopen networks for the host and the simulated VCU.

* :func:`open_bus`: a python-can bus from (interface, channel, bitrate):
  ``socketcan`` on the vehicle (the bitrate is set by systemd-networkd, not
  here), ``virtual`` in one process, ``slcan`` across processes over a
  ``socat`` pty pair.
* :func:`threaded_network`: canopen's usual network with python-can's
  Notifier thread, for real buses.
* :class:`SyncHub` and :class:`SyncNetwork`: python-can ``virtual`` buses in
  one process whose frames are delivered *before* ``send`` returns, on the
  sending thread. The simulator uses them so that a run is a deterministic
  function of its seed, at any speed: no thread decides when a frame arrives.
  Between the hub's own networks a frame goes straight into each receiver's
  queue (the virtual bus's copies and locked queues cost more than the rest of
  the simulated VCU); python-can carries it only when a bus outside the hub
  listens on the channel too.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import can
import canopen

log = logging.getLogger("rowpilot.can")

SLCAN_TTY_BAUD = 115200  # a pty ignores it; a real USB-serial adapter may not
NOTIFIER_TIMEOUT_S = 0.05  # the Notifier thread wakes this often to notice a shutdown

_channel_ids = itertools.count()
_wall_time = time.time  # (looked up once: the hub stamps every frame with it)

#: a raw frame's receiver: (29- or 11-bit identifier, data, extended identifier)
FrameHandler = Callable[[int, bytes, bool], None]


class FramePort(Protocol):
    """Raw CAN frames, for protocols without canopen's dictionary (J1939/ISOBUS)."""

    def send_frame(self, can_id: int, data: bytes) -> None: ...

    def close(self) -> None: ...


def open_bus(interface: str, channel: str, bitrate: int = 250000) -> can.BusABC:
    """A python-can bus; errors are python-can's (callers wrap them)."""
    if interface == "virtual":
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    if interface == "slcan":
        return can.Bus(interface="slcan", channel=channel, bitrate=bitrate,
                       tty_baudrate=SLCAN_TTY_BAUD, sleep_after_open=0.0)
    if interface == "socketcan":
        return can.Bus(interface="socketcan", channel=channel)
    raise ValueError(f"unsupported CAN interface {interface!r}")


class _BaseFrameListener(canopen.network.MessageListener):
    """canopen's listener, refusing 29-bit frames (counted as ``rejected:extended_id``
    in ``counters``): CANopen's identifiers are 11-bit, and canopen hands a frame to
    the subscribers of its number whatever its format, so a J1939/ISOBUS frame on a
    shared bus (or a stranger's) with identifier 0x181 would read as node 1's TPDO1."""

    def __init__(self, network: canopen.Network,
                 counters: collections.Counter[str] | None) -> None:
        super().__init__(network)
        self.counters = counters

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_extended_id and not msg.is_error_frame:
            if self.counters is not None:
                self.counters["rejected:extended_id"] += 1
            return
        super().on_message_received(msg)


def threaded_network(bus: can.BusABC,
                     counters: collections.Counter[str] | None = None) -> canopen.Network:
    """canopen network on ``bus`` with a Notifier thread delivering its 11-bit frames
    (29-bit ones are refused, counted in ``counters`` as ``rejected:extended_id``)."""
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = NOTIFIER_TIMEOUT_S
    net.listeners = [_BaseFrameListener(net, counters)]
    net.connect()
    return net


class SyncHub:
    """Networks on one virtual channel that deliver each other's frames at once."""

    def __init__(self, channel: str | None = None) -> None:
        self.channel = channel or f"rowpilot-sync-{next(_channel_ids)}"
        self.networks: list[SyncNetwork] = []
        self._pumping = False
        self._lock = threading.RLock()
        self.delivered = 0
        self.handler_errors = 0
        self.rejected_extended = 0  # 29-bit frames from outside the hub, not CANopen's
        self._mixed = False  # see _outside
        self._open: list[SyncNetwork] = []  # the networks whose bus is open, in order
        self._channel: object = None  # python-can's list of the channel's receive queues

    def network(self) -> SyncNetwork:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        net = SyncNetwork(bus, self)
        self.networks.append(net)
        self._open.append(net)
        self._channel = getattr(bus, "channel", None)
        return net

    def port(self, handler: FrameHandler) -> SyncPort:
        """A raw frame port on this hub (J1939): every frame goes to ``handler``."""
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        port = SyncPort(bus, self, handler)
        self.networks.append(port)
        self._open.append(port)
        self._channel = getattr(bus, "channel", None)
        return port

    def pump(self) -> None:
        """Deliver every queued frame (and what their handlers send in turn): network
        by network in the hub's order, each one's frames in the order they came."""
        with self._lock:
            if self._pumping:
                return  # the outer pump will pick up frames sent by handlers
            self._pumping = True
            try:
                self._drain(self._outside())
            finally:
                self._pumping = False

    def _drain(self, outside: bool, resume: SyncNetwork | None = None) -> None:
        """:meth:`pump`'s passes over the networks until one delivers nothing;
        ``resume``: the first pass starts at that network (one frame was just handed
        to it, as the pass would have), the passes after it from the first network."""
        nets = self.networks
        i = 0
        if resume is not None:
            i = next(k for k, n in enumerate(nets) if n is resume)
        busy = resume is not None
        while True:
            while i < len(nets):  # (a handler may open a network: it joins this pass)
                net = nets[i]
                i += 1
                bus = net.bus
                if bus is None:
                    continue
                rx = net.rx
                while True:
                    if rx:
                        can_id, data, timestamp, remote = rx.popleft()
                    elif outside and _pending(bus):  # from a bus outside the hub
                        msg = bus.recv(timeout=0)
                        if msg is None:
                            break
                        if msg.is_error_frame:
                            self.delivered += 1
                            busy = True
                            continue
                        if msg.is_extended_id and not isinstance(net, SyncPort):
                            # a 29-bit frame is no CANopen frame (see threaded_network)
                            self.rejected_extended += 1
                            busy = True
                            continue
                        can_id, data, timestamp, remote = (
                            msg.arbitration_id, msg.data, msg.timestamp,
                            msg.is_remote_frame)
                    else:
                        break
                    busy = True
                    self.delivered += 1
                    if remote:
                        continue
                    try:
                        net.notify(can_id, data, timestamp)
                    except Exception:
                        # as canopen's own listener: a bad frame must not stop
                        # the bus (it is counted and logged)
                        self.handler_errors += 1
                        log.warning("frame 0x%X: handler failed", can_id, exc_info=True)
            if not busy:
                return
            busy = False
            i = 0

    def _send(self, sender: SyncNetwork, can_id: int, data: Any, remote: bool) -> bool:
        """Queue a frame of ``sender`` for every other open network of the hub, as
        python-can's virtual bus would, and deliver it (see :meth:`pump`); False
        (nothing queued) when a bus outside the hub listens on the channel too: then
        python-can must carry the frame to it.

        The common case, two networks (the VCU and its host) and nothing queued,
        hands the frame over at once: what :meth:`pump` would do with it, in the same
        order, without its passes."""
        # what the virtual bus hands each receiver: the data as a bytearray, the
        # wall-clock time of the send (nothing here steers by it)
        payload, timestamp = bytearray(data), _wall_time()
        lock = self._lock
        lock.acquire()  # (not ``with``: it costs twice as much, for every frame)
        try:
            nets = self._open
            channel = self._channel
            # (:meth:`_outside`'s answer is False while the channel holds just the hub's
            # buses: asked only when that is not plainly so)
            if (self._mixed or type(channel) is not list or len(channel) != len(nets)) \
                    and self._outside():
                return False
            if self._pumping:  # sent by a handler: the outer pump delivers it
                frame = (can_id, payload, timestamp, remote)
                for n in nets:
                    if n is not sender:
                        n.rx.append(frame)
                return True
            if len(nets) == 2:
                a, b = nets
                other = b if a is sender else a if b is sender else None
                if other is not None and not a.rx and not b.rx:
                    self._pumping = True
                    try:
                        self.delivered += 1
                        if not remote:
                            try:
                                other.notify(can_id, payload, timestamp)
                            except Exception:
                                self.handler_errors += 1
                                log.warning("frame 0x%X: handler failed", can_id,
                                            exc_info=True)
                        # the handlers sent frames: the pump's passes, from here (the
                        # open networks are still a and b unless a handler opened or
                        # closed one: then any of them)
                        opened = self._open
                        if (a.rx or b.rx) if opened is nets and len(opened) == 2 \
                                else any(n.rx for n in opened):
                            self._drain(False, resume=other)
                    finally:
                        self._pumping = False
                    return True
            frame = (can_id, payload, timestamp, remote)
            for n in nets:
                if n is not sender:
                    n.rx.append(frame)
        finally:
            lock.release()
        self.pump()
        return True

    def _outside(self) -> bool:
        """Whether a bus outside the hub is (or was) on the channel: from then on the
        virtual bus carries the frames, and every network's bus is read too."""
        if not self._mixed:
            channel = self._channel
            self._mixed = not isinstance(channel, list) or len(channel) != len(self._open)
        return self._mixed

    def close(self) -> None:
        for net in self.networks:
            net.close()
        self.networks.clear()


class _Frame(can.Message):
    """A frame that python-can's virtual bus copies shallowly (it deep-copies each
    frame for each receiver; ours are never changed after sending)."""

    def __deepcopy__(self, memo: Any) -> _Frame:
        c = _Frame.__new__(_Frame)
        for k in _FRAME_SLOTS:
            setattr(c, k, getattr(self, k))
        return c


_FRAME_SLOTS = tuple(k for k in can.Message.__slots__ if k != "__weakref__")

#: a frame queued in the hub: (CAN id, data, wall-clock send time in s, remote)
_Queued = tuple[int, bytearray, float, bool]


def _pending(bus: can.BusABC) -> bool:
    """Whether python-can's virtual bus holds a frame (one sent from outside the hub)."""
    q = getattr(bus, "queue", None)
    return q is None or not q.empty()


class SyncNetwork(canopen.Network):
    """A canopen network whose sends are delivered synchronously by its hub."""

    def __init__(self, bus: can.BusABC, hub: SyncHub) -> None:
        super().__init__(bus)
        self.hub = hub
        self.alive = True
        #: frames sent by the hub's other networks, not yet delivered (see SyncHub.pump)
        self.rx: collections.deque[_Queued] = collections.deque()

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        if not self.alive:
            return  # a powered-off node sends nothing
        if self.bus is None:
            raise RuntimeError("Not connected to CAN bus")
        if not self.hub._send(self, can_id, data, remote):
            with self.send_lock:
                self.bus.send(_Frame(is_extended_id=can_id > 0x7FF, arbitration_id=can_id,
                                     data=bytes(data), is_remote_frame=remote))
            self.hub.pump()

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """canopen's :meth:`~canopen.Network.notify` (the identifier's subscribers, then
        the node scanner), with one look-up for the subscribers and the scanner asked
        only about a node it has not listed (its first test): every frame of the
        simulated bus comes through here."""
        callbacks = self.subscribers.get(can_id)
        if callbacks:
            for callback in callbacks:
                callback(can_id, data, timestamp)
        scanner = self.scanner
        if (can_id & 0x7F) not in scanner.nodes:
            scanner.on_message_received(can_id)

    def connect(self, *args: Any, **kwargs: Any) -> canopen.Network:
        return self  # frames are pumped, not read by a thread

    def disconnect(self) -> None:
        """canopen's way to close a network (a driver may use it): its nodes' PDO
        tasks stopped, as canopen does, then :meth:`close` (which leaves the hub)."""
        for node in self.nodes.values():
            if hasattr(node, "pdo"):
                node.pdo.stop()
        self.close()

    def close(self) -> None:
        self.alive = False
        if self.bus is not None:
            # by identity: a canopen network is a mapping, equal to any with the same nodes
            self.hub._open = [n for n in self.hub._open if n is not self]
            self.bus.shutdown()
            self.bus = None


class SyncPort(SyncNetwork):
    """A raw frame port on a :class:`SyncHub`: every frame heard goes to one handler
    (29-bit identifiers are the norm; the hub does not carry the IDE bit, so an
    identifier above 0x7FF is taken as extended)."""

    def __init__(self, bus: can.BusABC, hub: SyncHub, handler: FrameHandler) -> None:
        super().__init__(bus, hub)
        self.handler = handler

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.handler(can_id, bytes(data), can_id > 0x7FF)

    def send_frame(self, can_id: int, data: bytes) -> None:
        self.send_message(can_id, data)


class BusPort:
    """A raw frame port on a real python-can bus: frames are delivered by python-can's
    Notifier thread (the handler must lock what it shares with the loop)."""

    def __init__(self, bus: can.BusABC, handler: FrameHandler) -> None:
        self.bus = bus
        self.handler = handler
        self._lock = threading.Lock()
        self.notifier = can.Notifier(bus, [self._on_message], timeout=NOTIFIER_TIMEOUT_S)

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            self.handler(msg.arbitration_id, bytes(msg.data), bool(msg.is_extended_id))
        except Exception:  # a bad frame must not stop the bus
            log.warning("frame 0x%X: handler failed", msg.arbitration_id, exc_info=True)

    def send_frame(self, can_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=can_id, is_extended_id=True, data=data)
        with self._lock:
            self.bus.send(msg)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()
