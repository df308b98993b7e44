"""The shutdown budget (``pipeline.service.SHUTDOWN_BUDGET_S``): how long the daemon
takes from SIGTERM to exit, and the service's own shutdown when a part of it hangs.

* ``SIGTERM, real process``: ``rowpilot run --config config/mock.yaml`` in its own
  process, recording on; SIGTERM to exit, wall clock.
* ``hung recorder`` / ``hung hook``: the service in this process, its recorder's (or
  a tick hook's) close blocking for ever; ``Service.shutdown_s`` from the disengage
  to the return.
* ``clean, in process``: the same with nothing hung (the baseline of the same run).

    python bench/shutdown.py --runs 5
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil_tests.helpers import mock_service  # noqa: E402
from pipeline.service import SHUTDOWN_BUDGET_S, Service  # noqa: E402

READY_TIMEOUT_S = 30.0


def sigterm_once() -> float:
    """SIGTERM to exit of a real ``rowpilot run`` on mock devices, recording on."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "m.yaml"
        cfg.write_text(f"extends: {ROOT / 'config' / 'mock.yaml'}\n"
                       f"recording: {{enabled: true, dir: {tmp}/rec}}\n")
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", "--config",
                                 str(cfg)], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True,
                                env={**os.environ, "DEPTHAI_LEVEL": "error"})
        try:
            assert proc.stdout is not None
            t_end = time.monotonic() + READY_TIMEOUT_S
            while "tick=" not in proc.stdout.readline():  # a status line: the loop runs
                if time.monotonic() > t_end:
                    raise RuntimeError("the daemon did not start")
            time.sleep(1.0)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
            return time.monotonic() - t0
        finally:
            proc.kill()


def in_process_once(hang: str) -> float:
    svc, _ = mock_service()
    release = threading.Event()

    class HungRecorder:
        def write_tick(self, inputs: Any, outputs: Any) -> None:
            pass

        def close(self, timeout_s: float | None = None) -> None:
            release.wait(30)

    class HungHook:
        def __call__(self, service: Service, inputs: Any, outputs: Any) -> None:
            pass

        def close(self) -> None:
            release.wait(30)

    if hang == "recorder":
        svc.recorder = HungRecorder()
    elif hang == "hook":
        svc.hooks.append(HungHook())

    def stop(service: Service, inputs: Any, outputs: Any) -> None:
        service.request_stop("bench")

    svc.hooks.append(stop)
    svc.run(install_signals=False)
    release.set()
    assert svc.shutdown_s is not None
    return svc.shutdown_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    cases = [("clean, in process", lambda: in_process_once("")),
             ("hung recorder", lambda: in_process_once("recorder")),
             ("hung hook", lambda: in_process_once("hook")),
             ("SIGTERM, real process", sigterm_once)]
    print("| case | runs | shutdown s (min / median / max) | budget s | within |")
    print("|---|---|---|---|---|")
    for name, fn in cases:
        xs = [fn() for _ in range(args.runs)]
        ok = sum(x <= SHUTDOWN_BUDGET_S for x in xs)
        print(f"| {name} | {len(xs)} | {min(xs):.3f} / {statistics.median(xs):.3f} / "
              f"{max(xs):.3f} | {SHUTDOWN_BUDGET_S:g} | {ok}/{len(xs)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
