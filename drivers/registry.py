"""Backends found by name, imported lazily.

The YAML's ``driver:`` picks the backend; only the chosen backend's module is
imported, so a machine without depthai or a CAN adapter still runs the
simulated and mock ones. Mocks are built by the same factory as real drivers.
"""

from __future__ import annotations

import importlib
import typing
from dataclasses import dataclass, field
from typing import Any

from drivers.base import Device, GnssReceiver, SteeringVCU, StereoCamera, WheelAngleSensor
from drivers.clock import Clock
from drivers.errors import DriverConnectError, DriverError

#: (kind, driver name) -> "module:Class"
BACKENDS: dict[tuple[str, str], str] = {
    ("camera", "mock"): "drivers.mock:MockCamera",
    ("camera", "sim"): "drivers.sim.camera:SimCamera",
    ("camera", "oakd"): "drivers.oakd:OakdCamera",
    ("camera", "replay"): "drivers.replay:ReplayCamera",
    ("gnss", "mock"): "drivers.mock:MockGnss",
    ("gnss", "nmea_serial"): "drivers.gnss_serial:NmeaSerialGnss",
    ("vcu", "mock"): "drivers.mock:MockVcu",
    ("vcu", "canopen"): "drivers.canopen_vcu:CanopenVcu",
    ("vcu", "isobus"): "drivers.isobus_vcu:IsobusVcu",
    ("was", "mock"): "drivers.mock:MockWheelAngle",
    ("was", "vcu"): "drivers.was:VcuWheelAngle",
    ("was", "canopen_ai"): "drivers.was:CanopenAiWheelAngle",
}

_KIND_BASE: dict[str, type] = {
    "camera": StereoCamera,
    "gnss": GnssReceiver,
    "vcu": SteeringVCU,
    "was": WheelAngleSensor,
}


@dataclass
class DriverContext:
    """What some backends need besides their settings.

    :ivar vcu: the VCU driver (the ``vcu`` wheel-angle backend reads through it).
    :ivar world: the simulated world, for ``sim`` backends.
    :ivar network_factory: builds the canopen network for a bus; the
        simulator passes one that delivers frames synchronously.
    """

    vcu: SteeringVCU | None = None
    world: Any = None
    network_factory: Any = None
    extras: dict[str, Any] = field(default_factory=dict)


def names(kind: str) -> list[str]:
    """The backend names known for a device kind."""
    return sorted(n for k, n in BACKENDS if k == kind)


def backend_class(kind: str, name: str) -> type[Device]:
    """Import and return the backend class.

    :raises DriverError: unknown kind or name.
    :raises DriverConnectError: the backend's module cannot be imported (a
        library it needs is missing); the import error is the cause.
    """
    if kind not in _KIND_BASE:
        raise DriverError(f"unknown device kind {kind!r}; known: {', '.join(_KIND_BASE)}")
    target = BACKENDS.get((kind, name))
    if target is None:
        raise DriverError(f"no {kind} backend {name!r}; known: {', '.join(names(kind))}")
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverConnectError(f"{kind} backend {name!r} cannot be loaded: {exc}") from exc
    cls = getattr(module, cls_name)
    if not (isinstance(cls, type) and issubclass(cls, _KIND_BASE[kind])):
        raise DriverError(f"{target} is not a {_KIND_BASE[kind].__name__}")
    return typing.cast(type[Device], cls)


def create(kind: str, settings: Any, clock: Clock, context: DriverContext | None = None) -> Device:
    """Build (not open) the backend named by ``settings.driver``."""
    cls = backend_class(kind, settings.driver)
    return cls(settings, clock, context or DriverContext())
