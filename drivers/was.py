"""Wheel-angle sensor backends: through the VCU's status PDO, or a separate
CANopen analog-input node (such as the SYS TEC IO-X4) read through its EDS."""

from __future__ import annotations

import itertools
import logging
import threading
from typing import Any

import canopen

from drivers.base import WheelAngleSensor
from drivers.canopen_vcu import CanopenVcu
from drivers.clock import Clock
from drivers.errors import DriverConnectError, DriverProtocolError
from drivers.frozen import build
from drivers.isobus_vcu import IsobusVcu
from drivers.samples import WheelAngle
from drivers.settings import CanopenAiWasSettings, VcuWasSettings, WasCalibration
from firmware_bridge.transport import open_bus, threaded_network

log = logging.getLogger("rowpilot.was")


def counts_to_angle(counts: float, cal: WasCalibration) -> float:
    """Counts to degrees, left positive: ``lin + k * lin * |lin|`` (same as the VCU)."""
    lin = (counts - cal.zero_counts) / cal.counts_per_deg
    return lin + cal.ackermann_gain * lin * abs(lin)


class VcuWheelAngle(WheelAngleSensor):
    """The angle the VCU reports in TPDO1 (its own calibration and checks), or the
    estimated curvature an ISOBUS steering controller reports, as a wheel angle."""

    settings: VcuWasSettings

    def _open(self) -> None:
        vcu = getattr(self.context, "vcu", None)
        if not isinstance(vcu, CanopenVcu | IsobusVcu):
            raise DriverConnectError("wheel_angle driver 'vcu' needs vcu driver 'canopen' "
                                     "or 'isobus'")
        self._vcu: CanopenVcu | IsobusVcu = vcu

    def _latest(self) -> WheelAngle | None:
        st = self._vcu.status()
        if st is None or st.seq == 0:
            return None
        c = self.settings.calibration
        # (an ISOBUS controller has no counts: its estimated curvature is the reading)
        in_range = isinstance(self._vcu, IsobusVcu) or \
            c.min_counts <= st.was_raw_counts <= c.max_counts
        valid = self._vcu.was_valid() and in_range
        # (built without the frozen dataclass's per-field __setattr__: the same object)
        return build(WheelAngle, t_rx_ns=st.t_rx_ns, seq=st.seq, angle_deg=st.actual_angle_deg,
                     raw_counts=st.was_raw_counts, valid=valid)


class CanopenAiWheelAngle(WheelAngleSensor):
    """A potentiometer on a CANopen analog-input node.

    The node's EDS gives the object dictionary; its TPDO carrying the input is
    read from the EDS defaults (``tpdo`` in the settings) and the input object
    (``input_index:input_subindex``) is located in that mapping.
    """

    settings: CanopenAiWasSettings

    def __init__(self, settings: CanopenAiWasSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._lock = threading.Lock()
        self._last: tuple[int, int] | None = None  # (counts, t_rx_ns)
        self._seq = itertools.count(1)
        self._n = 0
        self.network: canopen.Network | None = None

    def _open(self) -> None:
        s = self.settings
        try:
            od = canopen.import_od(str(s.eds), s.node_id)
        except Exception as exc:
            raise DriverConnectError(f"was: cannot load EDS {s.eds}: {exc}") from exc
        try:
            entry = od[s.input_index]
            var = entry[s.input_subindex] if not isinstance(entry, canopen.objectdictionary
                                                            .ODVariable) else entry
        except KeyError as exc:
            raise DriverConnectError(f"was: {s.eds} has no object 0x{s.input_index:04X}:"
                                     f"{s.input_subindex}") from exc
        factory = getattr(self.context, "network_factory", None)
        self.network = factory(s.bus) if factory is not None else threaded_network(
            open_bus(s.bus.interface, s.bus.channel, s.bus.bitrate), self.counters)
        node = canopen.RemoteNode(s.node_id, od)
        self.network.add_node(node)
        node.tpdo.read(from_od=True)
        pdo = node.tpdo[s.tpdo]
        where = [k for k, v in enumerate(pdo) if (v.index, v.subindex) == (var.index,
                                                                          var.subindex)]
        if not where:
            names = ", ".join(v.name for v in pdo) or "nothing"
            raise DriverProtocolError(
                f"was: TPDO{s.tpdo} of node {s.node_id} does not map {var.name} "
                f"(0x{var.index:04X}:{var.subindex}); it maps {names}")
        self._position = where[0]
        pdo.add_callback(self._on_pdo)
        self._node = node
        node.nmt.state = "OPERATIONAL"

    def _on_pdo(self, pdo: Any) -> None:
        counts = int(pdo[self._position].raw)
        with self._lock:
            self._last = (counts, self.clock.monotonic_ns())
            self._n += 1

    def _latest(self) -> WheelAngle | None:
        with self._lock:
            last, n = self._last, self._n
        if last is None:
            return None
        counts, t = last
        c = self.settings.calibration
        valid = c.min_counts <= counts <= c.max_counts
        return WheelAngle(t_rx_ns=t, seq=n, angle_deg=counts_to_angle(counts, c),
                          raw_counts=counts, valid=valid)

    def _close(self) -> None:
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception:
                log.exception("was: disconnect")
