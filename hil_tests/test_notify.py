"""The systemd notify protocol against a real datagram socket standing in for systemd."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.notify import Notifier

from .helpers import mock_service


class FakeSystemd:
    """A datagram socket read by a thread, as systemd reads its notify socket."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[str] = []
        self._run = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while self._run:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                continue

    def received(self) -> list[str]:
        time.sleep(0.1)
        return list(self.messages)

    def close(self) -> None:
        self._run = False
        self._thread.join()
        self.sock.close()


@pytest.fixture
def fake_systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    fs = FakeSystemd(tmp_path / "notify.sock")
    yield fs
    fs.close()


def test_messages(fake_systemd: FakeSystemd) -> None:
    n = Notifier(fake_systemd.path)
    assert n.ready("up") and n.watchdog() and n.status("a\nb") and n.stopping()
    expected = ["READY=1\nSTATUS=up", "WATCHDOG=1", "STATUS=a b", "STOPPING=1"]
    assert fake_systemd.received() == expected


def test_abstract_socket_address() -> None:
    name = "rowpilot-test-notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(0.5)
    try:
        assert Notifier("@" + name).ready()
        assert sock.recv(100) == b"READY=1"
    finally:
        sock.close()


def test_without_systemd_everything_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.watchdog()


def test_a_vanished_socket_is_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "gone.sock"))
    assert n.watchdog() is False and n.errors == 1


def test_service_sends_ready_watchdog_status_stopping(fake_systemd: FakeSystemd) -> None:
    svc, _clk = mock_service(notifier=Notifier(fake_systemd.path))
    svc.notifier.notify = _paced(svc.notifier.notify)  # type: ignore[method-assign]
    assert svc.run(duration_s=2.0, install_signals=False) == 0
    msgs = fake_systemd.received()
    assert msgs[0].startswith("READY=1")
    assert msgs.count("WATCHDOG=1") == 10  # one per healthy tick
    assert any(m.startswith("STATUS=tick=") for m in msgs)
    assert msgs[-1] == "STOPPING=1"


def test_no_watchdog_kick_on_an_overrun_tick(fake_systemd: FakeSystemd) -> None:
    svc, clk = mock_service(notifier=Notifier(fake_systemd.path))
    svc.notifier.notify = _paced(svc.notifier.notify)  # type: ignore[method-assign]

    def slow(service, inputs, outputs):  # type: ignore[no-untyped-def]
        if outputs.tick == 3:
            clk.advance(0.3)

    svc.hooks.append(slow)
    svc.run(duration_s=2.0, install_signals=False)
    # ticks at 0, .2, .4 (overran to .7), .7 (late), .8 ... 1.8: ten ticks, nine on time
    assert fake_systemd.received().count("WATCHDOG=1") == 9


def _paced(send):  # type: ignore[no-untyped-def]
    """The manual clock runs the loop at CPU speed; give the reader thread time,
    as the real 5 Hz loop does."""

    def paced(*fields: str) -> bool:
        ok = bool(send(*fields))
        time.sleep(0.002)
        return ok

    return paced
