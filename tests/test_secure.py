"""The secure profile of `spikeloop secure-config`: TLS, user/password and access control, on loopback."""

from __future__ import annotations

import json
import stat
import threading
import time

import numpy as np
import pytest
import zenoh

from spikeloop.messages import Currents, Keys, Potentials, encode, zenoh_encoding
from spikeloop.nodes import runtime
from spikeloop.tools import secure_config
from spikeloop import config

from .test_closed_loop import by_suffix, decoded, read

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

CFG = config.load("paper-n15")
INIT, CTRL = CFG.init.steps, np.array(CFG.network.ctrl, dtype=np.uint32)
FORGED = 7.0  # within bounds and for V_ctrl: only the access control can keep it out
FAKE_V = -12.5  # a potential no plant of this run publishes


def session(path, **replace) -> zenoh.Session:
    conf = runtime.zenoh_config(file=str(path))
    for key, value in replace.items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


def test_generated_files_are_private_and_every_config_loads(tmp_path):
    paths = secure_config.generate(tmp_path / "sec", "lab/x", 17447)
    assert stat.S_IMODE((tmp_path / "sec").stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in (tmp_path / "sec").iterdir())
    for node, path in paths.items():
        conf = runtime.zenoh_config(file=str(path))
        listen = json.loads(conf.get_json("listen/endpoints"))
        if node == "plant":
            assert json.loads(conf.get_json("mode")) == "peer" and listen == ["tls/127.0.0.1:17447"]
            assert json.loads(conf.get_json("scouting/gossip/autoconnect_strategy"))["to_peer"] == "greater-zid"
        else:
            # a client of the plant: dialled by no one
            assert json.loads(conf.get_json("mode")) == "client" and listen == []
            assert json.loads(conf.get_json("connect/endpoints")) == ["tls/127.0.0.1:17447"]
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] and acl["default_permission"] == "deny"
        (rule,) = [r for r in acl["rules"] if r["id"] == "controller-puts"]
        assert rule["key_exprs"] == ["lab/x/controller/**"]
        # only the plant's clients take what it forwards
        assert any(r["id"] == "relayed" for r in acl["rules"]) == (node != "plant")


def test_only_the_controller_gets_a_current_applied(spawn, port, prefix, tmp_path):
    k = Keys(prefix)
    paths = secure_config.generate(tmp_path / "sec", prefix, port)
    path = tmp_path / "s.mcap"
    plant = spawn.node("plant", "--zenoh-config", str(paths["plant"]), "--prefix", prefix,
                       "--t-end", "2500", "--set", "controller.name=constant", "--progress", "0")
    plant.wait_for_text("waiting for", 60)
    # The strangers join before the recorder and the controller, so that their
    # links are up by the time the run goes (the probes below reach the
    # recorder through the plant, as the controller's currents do).
    # A node of this CA, but not the controller: it links up, and its puts on currents are denied.
    intruder = session(paths["recorder"])
    # No certificate at all, and the wrong password: neither gets a link.  As
    # clients they are refused at once; as peers they keep trying all run.
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        session(paths["recorder"], **{"transport/auth/usrpwd/password": "guess"})
    plain = zenoh.open(runtime.zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    wrong = session(paths["recorder"], **{"mode": "peer", "transport/auth/usrpwd/password": "guess"})
    # A second controller identity: it may put currents, but nothing under plant/.
    posing = session(paths["controller"])
    rec = spawn.node("recorder", "--zenoh-config", str(paths["recorder"]), "--prefix", prefix, "--out", str(path))
    ctl = spawn.node("controller", "--zenoh-config", str(paths["controller"]), "--prefix", prefix)
    awaited, stop, sent, peers = [INIT], threading.Event(), [0], {"intruder": 0, "plain": 0, "wrong": 0}
    watch = intruder.declare_subscriber(
        k.potentials, lambda s: awaited.__setitem__(0, int.from_bytes(s.payload.to_bytes()[4:12], "little"))
    )
    fake_pot = encode(Potentials(INIT + 1, 1.0, np.full(CFG.network.module_sizes[0] * 3, FAKE_V)))
    fake_applied = encode(Currents(INIT, CTRL, np.full(CTRL.size, FORGED), 0.0))

    def forge():
        while not stop.is_set() and sent[0] < 2000:
            data = encode(Currents(awaited[0], CTRL, np.full(CTRL.size, FORGED), 0.0))
            for name, s in (("intruder", intruder), ("plain", plain), ("wrong", wrong)):
                s.put(k.currents, data, encoding=zenoh_encoding(Currents))
                peers[name] = max(peers[name], len(s.info.peers_zid()))
            for s in (intruder, posing):
                s.put(k.potentials, fake_pot, encoding=zenoh_encoding(Potentials))
                s.put(k.applied, fake_applied, encoding=zenoh_encoding(Currents))
            # Puts each identity owns do arrive: the links the forgeries above would take are up.
            intruder.put(f"{prefix}/recorder/probe", b"recorder-probe")
            posing.put(f"{prefix}/controller/probe", b"controller-probe")
            sent[0] += 1
            time.sleep(0.003)

    t = threading.Thread(target=forge, daemon=True)
    t.start()
    try:
        assert plant.wait(90) == 0, plant.err[-3000:] + rec.err[-2000:] + ctl.err[-2000:]
        assert ctl.wait(20) == 0 and rec.wait(20) == 0, rec.err[-2000:]
    finally:
        stop.set()
        t.join(5)
        watch.undeclare()
        for s in (intruder, plain, wrong, posing):
            s.close()
    assert sent[0] > 100
    assert peers["intruder"] >= 1, "the intruder with a valid certificate linked up"
    assert peers["plain"] == 0 and peers["wrong"] == 0, peers
    summary, _, topics = read(path)
    assert summary is not None
    applied = decoded(topics, "plant/applied", Currents)[INIT:]
    assert len(applied) == 2500
    assert not any(np.any(a.amplitude == FORGED) for a in applied), "a forged current was applied"
    # Lock-step: the plant took every step with the real controller's input, however many forgeries raced it.
    assert all(np.all(a.amplitude == CFG.controller.constant) for a in applied)
    # Nor did the recorder, under the same rules, take the forged puts.
    assert all(not np.any(c.amplitude == FORGED) for c in decoded(topics, "controller/currents", Currents))
    # Only the plant may put under plant/: neither the recorder's nor the controller's identity got a sample in.
    assert {m.data for _, m in by_suffix(topics, "recorder/probe")} == {b"recorder-probe"}
    assert {m.data for _, m in by_suffix(topics, "controller/probe")} == {b"controller-probe"}
    pots = [m.data for _, m in by_suffix(topics, "plant/potentials")]
    assert len(pots) == INIT + 2500 + 1 and fake_pot not in pots, "a forged Potentials was recorded"
    assert fake_applied not in [m.data for _, m in by_suffix(topics, "plant/applied")], "a forged applied was recorded"
