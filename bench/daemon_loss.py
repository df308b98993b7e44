"""The daemon against a VCU in another process, in real time (hil_tests/test_daemon.py's
set-up): how long the daemon takes to disengage when the VCU process dies, and how
long the VCU takes to put the valve neutral when the daemon dies. Repeats each
``--runs`` times and prints min / median / max against issue 5's goals.

    python bench/daemon_loss.py --runs 5
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil_tests.test_daemon import (  # noqa: E402
    HOST_DISENGAGE_GOAL_S,
    VCU_NEUTRAL_GOAL_S,
    engaged,
)


def once(kill_vcu: bool) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        link, vcu, gps, d = engaged(Path(tmp))
        try:
            time.sleep(1.0)
            t_kill = time.monotonic()
            if kill_vcu:
                vcu.kill()
                return d.wait_for(r"event vcu_lost", 3) - t_kill
            d.proc.send_signal(signal.SIGKILL)
            d.proc.wait(5)
            ev = vcu.wait_for(lambda e: e["event"] == "state" and e["state"] == "FAULT"
                              and e["t_s"] >= t_kill, 3)
            return float(ev["t_s"] - ev["last_host_frame_t_s"])
        finally:
            d.stop()
            vcu.close()
            gps.close()
            link.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    n = ap.parse_args().runs
    host = [once(True) for _ in range(n)]
    neutral = [once(False) for _ in range(n)]
    print("| figure | goal ms | min ms | median ms | max ms | runs within goal |")
    print("|---|---|---|---|---|---|")
    for name, goal, xs in (("daemon disengages after the VCU dies", HOST_DISENGAGE_GOAL_S, host),
                           ("VCU neutral after the daemon's last frame", VCU_NEUTRAL_GOAL_S,
                            neutral)):
        ok = sum(x <= goal for x in xs)
        print(f"| {name} | {goal * 1000:.0f} | {min(xs) * 1000:.0f} | "
              f"{statistics.median(xs) * 1000:.0f} | {max(xs) * 1000:.0f} | {ok}/{len(xs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
