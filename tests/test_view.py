"""`spikeloop view`: a Foxglove WebSocket client sees the live loop and decodes it with the official decoder."""

from __future__ import annotations

import asyncio
import json
import struct
import sys
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from spikeloop import config  # noqa: E402
from spikeloop.messages import Keys  # noqa: E402
from spikeloop.nodes.common import free_port  # noqa: E402

# foxglove-sdk 0.30 accepts only the new name of the protocol; its messages are
# those of ws-protocol's spec for foxglove.websocket.v1, which the client offers too.
SUBPROTOCOL = "foxglove.sdk.v1"
OFFERED = [SUBPROTOCOL, "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


async def watch(url: str, topic: str, want: int, timeout: float) -> tuple[dict, list[tuple[int, bytes]]]:
    """Subscribe to `topic` once it is advertised; returns its advertisement and `want` (timestamp, payload) frames."""
    frames: list[tuple[int, bytes]] = []
    async with websockets.connect(url, subprotocols=OFFERED, max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channel = None
        async with asyncio.timeout(timeout):
            while len(frames) < want:
                raw = await ws.recv()
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg["op"] == "advertise" and channel is None:
                        for ch in msg["channels"]:
                            if ch["topic"] == topic:
                                channel = ch
                                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
                    continue
                assert raw[0] == MESSAGE_DATA
                sub, ts = struct.unpack_from("<IQ", raw, 1)
                assert sub == 7
                frames.append((ts, bytes(raw[13:])))
    return channel, frames


def test_view_serves_the_live_loop_to_a_foxglove_client(spawn, port, prefix):
    k = Keys(prefix)
    ws_port = free_port()
    # A long lock-step run with a cheap controller: it is still going while the client watches.
    run = spawn.node("run", "paper-n15", "--controller", "random", "--t-end", "200000", "--port", str(port),
                     "--prefix", prefix, "--out", str(spawn.logdir / "run.mcap"), "--progress", "0")
    view = spawn.node("view", "--prefix", prefix, "--connect", f"tcp/127.0.0.1:{port}", "--port", str(ws_port))
    view.wait_for_text("serving", timeout=60)
    channel, frames = asyncio.run(watch(f"ws://127.0.0.1:{ws_port}", k.potentials, 50, timeout=120))
    assert run.popen.poll() is None, "the run ended before the client saw it live"
    assert channel["encoding"] == "cdr" and channel["schemaEncoding"] == "ros2msg"
    assert channel["schemaName"] == "spikeloop_msgs/msg/Potentials"
    decode = DecoderFactory().decoder_for(
        "cdr", Schema(id=1, name=channel["schemaName"], encoding="ros2msg", data=channel["schema"].encode())
    )
    cfg = config.load("paper-n15")
    steps = []
    for ts, payload in frames:
        msg = decode(payload)
        assert len(msg.v) == 15 and np.all(np.isfinite(msg.v))
        assert msg.time_ms == (msg.step - cfg.init.steps) * cfg.neuron.dt
        assert abs(ts - time.time_ns()) < 600e9  # stamped with the wall clock it arrived at
        steps.append(msg.step)
    # In order and without repeats; a slow client may drop frames, so gaps are allowed.
    assert all(b > a for a, b in zip(steps, steps[1:])), steps
    run.interrupt()
    assert run.wait(60) in (0, 130)
    view.interrupt()
    assert view.wait(30) == 0
    assert "messages forwarded" in view.err


def test_view_without_the_sdk_names_the_extra(tmp_path):
    import subprocess

    code = ("import sys, builtins; real = builtins.__import__\n"
            "def imp(name, *a, **k):\n"
            "    if name == 'foxglove': raise ImportError(name)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = imp\n"
            "from spikeloop.nodes import view; sys.exit(view.main([]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip() == "spikeloop view: spikeloop view needs the foxglove-sdk package: pip install 'spikeloop[view]'"
