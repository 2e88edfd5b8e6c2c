"""The simulated plant (spikeloop/plant.py): one step against the map and the soft / hard synapse by hand."""

from __future__ import annotations

import numpy as np
import pytest

from spikeloop import config, network, plant

from .by_hand import hand_s, hand_step


def hand_internal(net, v, sigma=0.38):
    """I_internal,i = sum_{j in N_i} S(v_j) I_{ex|in}, from the edge list."""
    cur = np.zeros(net.n)
    for j, i in zip(net.src, net.dst):
        w = net.i_in if net.inhibitory[j] else net.i_ex
        cur[i] += hand_s(v[j], sigma) * w
    return cur


class TestPlant:
    def test_reset_state(self, n15):
        p = plant.Plant(n15, network.generate(n15, 0))
        assert np.all(p.state.v == -65.0) and np.all(p.state.u == 0.0) and p.state.k == 0

    def test_soft_synapse_step_by_hand(self, n15):
        net = network.generate(n15, 4)
        p = plant.Plant(n15, net)
        rng = np.random.default_rng(0)
        p.state.v = rng.uniform(-70.0, 40.0, 15)
        p.state.v[[0, 5, 10]] = [30.0, 25.0, 80.0]
        p.state.u = rng.uniform(-14.0, 3.0, 15)
        v0, u0 = p.state.v.copy(), p.state.u.copy()
        ext = rng.uniform(0.0, 5.0, 15)
        np.testing.assert_allclose(p.internal_current(), hand_internal(net, v0), rtol=1e-12, atol=1e-12)
        p.advance(ext)
        cur = hand_internal(net, v0) + ext
        for i in range(15):
            ev, eu = hand_step(v0[i], u0[i], cur[i])
            assert p.state.v[i] == pytest.approx(ev, rel=1e-12, abs=1e-9)
            assert p.state.u[i] == pytest.approx(eu, rel=1e-12, abs=1e-12)
        assert p.state.k == 1

    @pytest.mark.parametrize("tau", [1, 3])
    def test_hard_synapse_by_hand(self, n15, tau):
        """Hard synapse: I_ex / I_in while j fired at one of the last tau steps (k-tau, k]."""
        cfg = config.load("paper-n15", ["synapse.model=hard", f"synapse.tau={tau}"])
        net = network.generate(cfg, 1)
        p = plant.Plant(cfg, net)
        rng = np.random.default_rng(5)
        fires: list[np.ndarray] = []
        n_fired = 0
        for k in range(40):
            v0, u0 = p.state.v.copy(), p.state.u.copy()
            fires.append(v0 >= 30.0)
            n_fired += int(fires[-1].sum())
            recent = np.any(np.array(fires[-tau:]), axis=0)
            internal = np.zeros(15)
            for j, i in zip(net.src, net.dst):
                if recent[j]:
                    internal[i] += -3.0 if net.inhibitory[j] else 15.0
            ext = np.zeros(15)
            ext[:5] = rng.uniform(0.0, 40.0, 5)
            p.advance(ext)
            for i in range(15):
                ev, eu = hand_step(v0[i], u0[i], internal[i] + ext[i])
                assert p.state.v[i] == pytest.approx(ev, rel=1e-12, abs=1e-9), (k, i)
                assert p.state.u[i] == pytest.approx(eu, rel=1e-12, abs=1e-12), (k, i)
        assert n_fired > 5  # the check exercised actual synaptic events

    def test_hard_synapse_silent_gives_zero_current(self, n15):
        cfg = config.load("paper-n15", ["synapse.model=hard"])
        p = plant.Plant(cfg, network.generate(cfg, 0))
        assert np.all(p.internal_current() == 0.0)

    def test_apply_control_only_touches_ctrl(self, n15):
        net = network.generate(n15, 2)
        a, b = plant.Plant(n15, net), plant.Plant(n15, net)
        for pl in (a, b):
            for cur in pl.init_currents(2):
                pl.advance(cur)
        i_ctrl = np.array([1.0, 5.0, 10.0, 20.0, 40.0])
        v_before = a.state.v.copy()
        a.apply_control(i_ctrl)
        b.advance(np.zeros(15))
        diff = a.state.v - b.state.v
        fired = v_before >= 30.0
        expect = np.zeros(15)
        expect[:5] = np.where(fired[:5], 0.0, i_ctrl)  # dt = 1; a firing neuron ignores input
        np.testing.assert_allclose(diff, expect, rtol=0, atol=1e-9)
        assert np.array_equal(a.state.u, b.state.u)
        # non-contiguous V_ctrl
        cfg = config.load("paper-n15", ["network.ctrl=[10, 11, 12, 13, 14]", "network.v2=[0, 1, 2, 3, 4]"])
        net = network.generate(cfg, 0)
        a, b = plant.Plant(cfg, net), plant.Plant(cfg, net)
        a.apply_control(np.full(5, 7.0))
        b.advance(np.zeros(15))
        d = a.state.v - b.state.v
        assert np.allclose(d[10:], 7.0) and np.all(d[:10] == 0.0)

    def test_init_currents(self, n15):
        net = network.generate(n15, 0)
        p = plant.Plant(n15, net)
        a = p.init_currents(3)
        assert a.shape == (10, 15)
        assert np.array_equal(a, plant.Plant(n15, network.generate(n15, 9)).init_currents(3))
        assert not np.array_equal(a, p.init_currents(4))
        assert a.min() >= 0.0 and a.max() < 10.0
        many = np.concatenate([p.init_currents(s) for s in range(40)])
        assert abs(many.mean() - 5.0) < 0.3  # uniform on [0, 10): mean 5, se ~0.08
        cfg = config.load("paper-n15", ["init.distribution=normal", "init.amplitude=4", "init.steps=7"])
        q = plant.Plant(cfg, network.generate(cfg, 0))
        b = q.init_currents(3)
        assert b.shape == (7, 15) and b.min() < 0.0
        allb = np.concatenate([q.init_currents(s) for s in range(40)])
        assert abs(allb.std() - 4.0) < 0.4 and abs(allb.mean()) < 0.5
