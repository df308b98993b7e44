"""Replay a recording through the pipeline's step, bit for bit.

The step is rebuilt from the recording alone (its machine config, camera
calibration and attached files), fed every tick's recorded inputs at the
recorded times, and its outputs are compared with the recorded ones. An
unchanged build gives identical outputs; the first difference is reported
with its tick and field. A recording made under the simulator's
``bad_command`` fault does not replay (the fault is injected outside the
step).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.samples import CameraCalibration
from pipeline.config.machine import MachineConfig, machine_from_plain
from pipeline.recording import (
    FIX_TOPIC,
    FRAME_TOPIC,
    TICK_TOPIC,
    VCU_TOPIC,
    WAS_TOPIC,
    Recording,
    iter_ticks,
    outputs_plain,
    read,
)
from pipeline.step import Inputs, Pipeline


class ReplayError(Exception):
    """A recording that cannot be replayed (not one of ours, missing pieces)."""


@dataclass
class Mismatch:
    tick: int
    t_ns: int
    field: str
    recorded: Any
    replayed: Any

    def __str__(self) -> str:
        return (f"tick {self.tick} (t={self.t_ns / 1e9:.3f} s): {self.field}: recorded "
                f"{self.recorded!r}, replayed {self.replayed!r}")


@dataclass
class ReplayResult:
    ticks: int
    mismatch: Mismatch | None
    truncated: str | None
    outputs: list[dict[str, Any]]


def first_difference(a: Any, b: Any, path: str = "outputs") -> tuple[str, Any, Any] | None:
    """The first field where ``a`` (recorded) and ``b`` (replayed) differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return f"{path}.{k}", a.get(k, "<absent>"), b.get(k, "<absent>")
            d = first_difference(a[k], b[k], f"{path}.{k}")
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path} (length)", len(a), len(b)
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = first_difference(x, y, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    if type(a) is not type(b) or a != b:
        if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
            return None
        return path, a, b
    return None


def rebuild(rec: Recording, workdir: Path) -> tuple[MachineConfig, CameraCalibration | None,
                                                      str]:
    """The machine (files it read restored into ``workdir``), calibration, kernels."""
    meta = rec.meta
    if "machine" not in meta:
        raise ReplayError("not a rowpilot recording (no 'rowpilot' metadata)")
    m = machine_from_plain(json.loads(meta["machine"]))
    rtk = m.guidance.rtk
    for name, data in rec.attachments.items():
        role, _, orig = name.partition(":")
        f = workdir / f"{role}-{Path(orig).name}"
        f.write_bytes(data)
        if role == "rtk_line" and rtk.line is not None:
            rtk = dataclasses.replace(rtk, line=dataclasses.replace(rtk.line, file=f))
        elif role == "bias":
            rtk = dataclasses.replace(rtk, bias_file=f)
    # replay writes nothing: no recorded path, no saved bias, no recording
    rtk = dataclasses.replace(rtk, record_path=None)
    m = dataclasses.replace(m, guidance=dataclasses.replace(m.guidance, rtk=rtk),
                            recording=dataclasses.replace(m.recording, enabled=False))
    cal_d = json.loads(meta.get("calibration", "null"))
    cal = CameraCalibration(**cal_d) if cal_d else None
    return m, cal, meta.get("kernels", "auto")


def replay(paths: Sequence[Path], check: bool = True, kernels: str | None = None
           ) -> ReplayResult:
    """Run the step over the recording; with ``check``, stop at the first difference."""
    from pipeline.app import build_guide

    rec = read(paths)
    if not any(t == TICK_TOPIC for t, _, _ in rec.messages):
        raise ReplayError(f"no ticks in {', '.join(str(p) for p in paths)}"
                          + (f" ({rec.truncated})" if rec.truncated else ""))
    first_index = rec.meta.get("file_index", "0")
    if first_index != "0":
        raise ReplayError(f"{paths[0]} is file {first_index} of its session: replay starts "
                          "from the session's first file (give all of them, in order)")
    with tempfile.TemporaryDirectory(prefix="rowpilot-replay-") as tmp:
        machine, cal, rec_kernels = rebuild(rec, Path(tmp))
        pipe = Pipeline(machine, build_guide(machine, cal, kernels or rec_kernels))
        state = pipe.initial_state()
        outs: list[dict[str, Any]] = []
        n = 0
        for msg, named in iter_ticks(rec):
            missing = [t for t, s in named.items() if s is KeyError]
            if missing:
                raise ReplayError(f"tick {msg['tick']}: the recording lacks the {missing} "
                                  "sample it names")
            i = msg["inputs"]
            inp = Inputs(t_ns=msg["t_ns"], frame=named[FRAME_TOPIC], fix=named[FIX_TOPIC],
                         vcu=named[VCU_TOPIC], was=named[WAS_TOPIC],
                         operator_engage=i["operator_engage"],
                         operator_disengage=i["operator_disengage"], overruns=i["overruns"],
                         errors=tuple(i["errors"]))
            state, out = pipe.step(state, inp, msg["t_ns"])
            got = json.loads(json.dumps(outputs_plain(out), allow_nan=False))
            outs.append(got)
            n += 1
            if check:
                d = first_difference(msg["outputs"], got)
                if d is not None:
                    return ReplayResult(n, Mismatch(msg["tick"], msg["t_ns"], *d),
                                        rec.truncated, outs)
    return ReplayResult(n, None, rec.truncated, outs)
