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
from spikeloop.messages import BY_SCHEMA_NAME, Keys  # noqa: E402
from spikeloop.nodes.runtime import free_port  # noqa: E402

from .test_recordings import write_recording  # noqa: E402

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

# foxglove-sdk 0.30 accepts only the new name of the protocol; its messages are
# those of ws-protocol's spec for foxglove.websocket.v1, which the client offers too.
SUBPROTOCOL = "foxglove.sdk.v1"
OFFERED = [SUBPROTOCOL, "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


class Client:
    """A Foxglove WebSocket client subscribed to one topic once it is advertised."""

    def __init__(self, ws, topic: str):
        self.ws, self.topic, self.channel = ws, topic, None
        self.said: list[str] = []  # the server's text messages other than advertise, for a failure's message

    async def frames(self, want: int, timeout: float) -> list[tuple[int, bytes]]:
        """The next `want` (timestamp, payload) frames of the topic."""
        out: list[tuple[int, bytes]] = []
        try:
            await asyncio.wait_for(self._read(out, want), timeout)
        except TimeoutError:
            raise AssertionError(f"{len(out)} of {want} frames of {self.topic} within {timeout} s; "
                                 f"channel {self.channel}; server said {self.said[-5:]}") from None
        return out

    async def _read(self, out: list, want: int) -> None:
        while len(out) < want:
            raw = await self.ws.recv()
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] != "advertise":
                    self.said.append(raw[:300])
                if msg["op"] == "advertise" and self.channel is None:
                    for ch in msg["channels"]:
                        if ch["topic"] == self.topic:
                            self.channel = ch
                            await self.ws.send(json.dumps(
                                {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
                continue
            assert raw[0] == MESSAGE_DATA
            sub, ts = struct.unpack_from("<IQ", raw, 1)
            assert sub == 7
            out.append((ts, bytes(raw[13:])))

    def decoder(self):
        ch = self.channel
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg"
        return DecoderFactory().decoder_for("cdr", Schema(id=1, name=ch["schemaName"], encoding="ros2msg",
                                                          data=ch["schema"].encode()))


def connect(url: str):
    return websockets.connect(url, subprotocols=OFFERED, max_size=None)


def start_loop(spawn, prefix: str, view_port: int, label: str):
    """Plant and a cheap controller in a long lock-step run, the plant linked to the viewer's session."""
    port = free_port()
    ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--controller", "random",
                     label=f"controller-{label}")
    plant = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{view_port}",
                       "--prefix", prefix, "--config", "paper-n15", "--no-recorder", "--t-end", "200000",
                       "--progress", "0", label=f"plant-{label}")
    return plant, ctl


def check_potentials(decode, frames) -> list[int]:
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
    return steps


def test_view_serves_the_live_loop_and_outlives_its_nodes(spawn, prefix):
    k = Keys(prefix)
    ws_port, bus_port = free_port(), free_port()
    view = spawn.node("view", "--prefix", prefix, "--listen", f"tcp/127.0.0.1:{bus_port}", "--port", str(ws_port))
    view.wait_for_text("serving", timeout=60)

    async def session():
        async with connect(f"ws://127.0.0.1:{ws_port}") as ws:
            assert ws.subprotocol == SUBPROTOCOL
            client = Client(ws, k.potentials)
            plant, ctl = start_loop(spawn, prefix, bus_port, "first")
            first = await client.frames(50, timeout=120)
            assert plant.popen.poll() is None, "the run ended before the client saw it live"
            assert client.channel["schemaName"] == "spikeloop_msgs/msg/Potentials"
            check_potentials(client.decoder(), first)
            # The plant and controller go away; a new run on the same prefix comes.
            plant.interrupt()
            ctl.interrupt()
            await asyncio.to_thread(plant.wait, 60)
            await asyncio.to_thread(ctl.wait, 60)
            plant2, _ = start_loop(spawn, prefix, bus_port, "second")
            decode = client.decoder()
            last = int(decode(first[-1][1]).step)
            # Frames of the first run may still be queued; the second run starts again from step 0.
            while True:
                (frame,) = await client.frames(1, timeout=180)
                step = int(decode(frame[1]).step)
                if step < last:
                    break
                last = step
            second = [frame, *await client.frames(19, timeout=180)]
            assert plant2.popen.poll() is None
            return client, first, second

    client, first, second = asyncio.run(session())
    check_potentials(client.decoder(), second)
    view.interrupt()
    assert view.wait(30) == 130  # it serves until Ctrl-C
    assert "messages forwarded" in view.err


def test_view_serves_a_recording_with_its_bytes_and_times(spawn, tmp_path):
    rec = tmp_path / "run.mcap"
    made = write_recording(rec, prefix="lab/run7")
    k = Keys("lab/run7")
    recorded = [(t, d) for topic, _, d, t in made["written"] if topic == k.potentials]
    ws_port = free_port()
    view = spawn.node("view", str(rec), "--port", str(ws_port))
    view.wait_for_text("serving", timeout=60)

    async def session():
        async with connect(f"ws://127.0.0.1:{ws_port}") as ws:
            client = Client(ws, k.potentials)
            return client, await client.frames(len(recorded), timeout=120)

    client, frames = asyncio.run(session())
    # Message Data frames carry the recorded log time and the recorded bytes, unchanged.
    assert frames == recorded
    decode = client.decoder()
    assert [int(decode(p).step) for _, p in frames] == list(range(len(recorded)))
    view.wait_for_text("played", timeout=60)
    view.interrupt()
    assert view.wait(30) == 130  # it serves until Ctrl-C


def test_a_recording_served_to_a_client_that_subscribes_every_channel_loses_none(spawn, tmp_path):
    rec = tmp_path / "run.mcap"
    made = write_recording(rec)
    k = Keys("spikeloop")
    ws_port = free_port()
    view = spawn.node("view", str(rec), "--port", str(ws_port))
    view.wait_for_text("serving", timeout=60)

    async def session():
        got: dict[int, int] = {}
        async with connect(f"ws://127.0.0.1:{ws_port}") as ws:
            topics: dict[int, str] = {}
            while True:  # every channel is advertised before any subscription (one advertise message)
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    topics.update({ch["id"]: ch["topic"] for ch in msg["channels"]})
                    break
            subs = [{"id": i, "channelId": c} for i, c in enumerate(topics)]
            for sub in subs:  # one channel a message, as Foxglove does: the first must not start playback alone
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                await asyncio.sleep(0.05)
            while sum(got.values()) < want:  # until every sample came, or none for 10 s
                try:
                    raw = await asyncio.wait_for(ws.recv(), 10)
                except TimeoutError:
                    break
                if isinstance(raw, bytes) and raw[0] == MESSAGE_DATA:
                    sub = struct.unpack_from("<I", raw, 1)[0]
                    got[sub] = got.get(sub, 0) + 1
            return {topics[subs[i]["channelId"]]: n for i, n in got.items()}

    shown = {t for t, schema, _, _ in made["written"] if schema in BY_SCHEMA_NAME}
    want = sum(1 for t, schema, _, _ in made["written"] if schema in BY_SCHEMA_NAME)
    got = asyncio.run(session())
    assert got.get(k.runinfo) == 1 and sum(got.values()) == want and set(got) == shown, got
    view.interrupt()
    assert view.wait(30) == 130  # it serves until Ctrl-C
    assert "on_unsubscribe" not in view.err and "Callback failed" not in view.err, view.err[-2000:]


def test_view_without_the_sdk_names_the_extra(tmp_path):
    import subprocess

    code = ("import sys, builtins; real = builtins.__import__\n"
            "def imp(name, *a, **k):\n"
            "    if name == 'foxglove': raise ImportError(name)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = imp\n"
            "from spikeloop.tools import cli; sys.exit(cli.main(['view']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip() == "spikeloop view: it needs the foxglove-sdk package: pip install 'spikeloop[view]'"
