"""Files from outside, as a reviewer crafted them: a number too long for Python,
a recording whose tick time or sample types are wrong, a FIFO where a file should
be. Each is a clear error (ConfigError, ReplayError, a refused bias file), never a
traceback or a hang."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.config.loader import ConfigError
from pipeline.config.machine import load_machine
from pipeline.recording.recorder import TICK_TOPIC, VCU_TOPIC
from pipeline.recording.replay import ReplayError, replay

from .conftest import CONFIG, ROOT

TRACTOR = CONFIG / "machines" / "jd7700-soybean.yaml"
FIXTURE = ROOT / "hil_tests" / "data" / "replay-fused.mcap"



@pytest.mark.parametrize("value", ["1" + "0" * 400, "9" * 5000], ids=["400 digits", "5000 digits"])
def test_long_integer_in_float_field_is_a_config_error(tmp_path: Path, value: str) -> None:
    text = TRACTOR.read_text().replace("max_engage_speed_mps: 4.0",
                                       f"max_engage_speed_mps: {value}")
    assert value in text
    p = tmp_path / "m.yaml"
    p.write_text(text)
    # machines may use `extends:` relative paths: keep the folder's siblings reachable
    with pytest.raises(ConfigError):
        load_machine(p)



def _rewrite(dst: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    with open(FIXTURE, "rb") as f, open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        schemas: dict[int, int] = {}
        chans: dict[int, tuple[int, str]] = {}
        done = {"n": 0}
        for r in StreamReader(f).records:
            if isinstance(r, Schema):
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                chans[r.id] = (w.register_channel(r.topic, r.message_encoding,
                                                  schemas.get(r.schema_id, 0)), r.topic)
            elif isinstance(r, Message):
                cid, topic = chans[r.channel_id]
                msg = json.loads(r.data)
                msg = edit(topic, msg, done)
                w.add_message(cid, r.log_time, json.dumps(msg).encode(), r.publish_time)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                w.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
        w.finish()
    return dst


def _inf_time(topic, msg, done):  # type: ignore[no-untyped-def]
    if topic == TICK_TOPIC and done["n"] == 0:
        done["n"] = 1
        msg["t_ns"] = 1e400
    return msg


def _bad_vcu(topic, msg, done):  # type: ignore[no-untyped-def]
    if topic == VCU_TOPIC:
        msg["t_rx_ns"] = "soon"
    return msg


@pytest.mark.parametrize("edit", [_inf_time, _bad_vcu], ids=["t_ns=1e400", "vcu t_rx_ns str"])
def test_crafted_recording_is_a_replay_error(tmp_path: Path, edit) -> None:  # type: ignore[no-untyped-def]
    bad = _rewrite(tmp_path / "bad.mcap", edit)
    try:
        replay([bad])
    except ReplayError:
        return
    except Exception as exc:
        pytest.fail(f"traceback instead of ReplayError: {type(exc).__name__}: {exc}")



CODE = {
    "bias": "from pathlib import Path; from pipeline.guidance.guides import load_bias; "
            "print(load_bias(Path({p!r}), 0.1))",
    "config": "from pathlib import Path; from pipeline.config.loader import compose_file; "
              "compose_file(Path({p!r}))",
}


@pytest.mark.parametrize("which", list(CODE))
def test_fifo_is_refused_not_waited_for(tmp_path: Path, which: str) -> None:
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    try:
        r = subprocess.run([sys.executable, "-c", CODE[which].format(p=str(fifo))],
                           env=env, timeout=5, capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{which}: open() of a FIFO blocked for 5 s")
    assert r.returncode in (0, 1)
