"""The systemd notify protocol, written directly to ``$NOTIFY_SOCKET``.

``READY=1`` once the drivers are up, ``WATCHDOG=1`` on each healthy tick,
``STATUS=...`` for ``systemctl status``, ``STOPPING=1`` on shutdown. Without
``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op. A socket error
is counted and never stops the loop (the socket is non-blocking).
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Datagrams to the socket systemd gave us (path or abstract ``@name``)."""

    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        self.errors = 0
        self.sent: list[str] = []
        self._sock: socket.socket | None = None
        if addr:
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)  # a stuck reader must never stall the loop

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def watchdog_interval_s(self) -> float | None:
        """systemd's ``WATCHDOG_USEC`` for this process, seconds, if set."""
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and pid != str(os.getpid())):
            return None
        try:
            return int(usec) / 1e6
        except ValueError:
            return None

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False if not sent."""
        if self._sock is None or self.address is None:
            return False
        msg = "\n".join(f.replace("\n", " ") for f in fields)
        try:
            self._sock.sendto(msg.encode("utf-8", "replace"), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent.append(msg)
        if len(self.sent) > 100:
            del self.sent[:50]
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
