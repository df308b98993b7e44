"""The driver exception tree.

Every backend raises only these; errors of the libraries underneath
(pyserial, python-can, canopen, depthai) are re-raised ``from`` their cause::

    DriverError
    ├── DriverConnectError    opening or bringing up a device failed
    ├── DriverTimeoutError    a device did not answer in time
    ├── DriverProtocolError   a device answered with something we do not accept
    └── CommandRejected       a command failed its checks and was not sent
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of all driver errors."""


class DriverConnectError(DriverError):
    """A device could not be opened, found, or brought up."""


class DriverTimeoutError(DriverError):
    """A device did not answer within its deadline."""


class DriverProtocolError(DriverError):
    """A device sent data that breaks its protocol or contract."""


class CommandRejected(DriverError):
    """A command (NaN, out of range, wrong state) was refused before sending."""


class SampleRejected(DriverError):
    """A sample from a device failed the interface's checks and was dropped."""
