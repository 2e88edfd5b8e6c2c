"""The u observer (spikeloop/observer.py): u reconstructed exactly from the observed potentials."""

from __future__ import annotations

import numpy as np
import pytest

from spikeloop import config, network, observer, plant

from .by_hand import FS


class TestObserver:
    @pytest.mark.parametrize("model", ["soft", "hard"])
    def test_reconstructs_u_exactly(self, model):
        cfg = config.load("paper-n15", [f"synapse.model={model}"])
        net = network.generate(cfg, 3)
        p = plant.Plant(cfg, net)
        obs = observer.UObserver(net.n, p.p)
        rng = np.random.default_rng(1)
        inputs = list(p.init_currents(3))
        for _ in range(30):
            e = np.zeros(15)
            e[:5] = rng.uniform(0.0, 40.0, 5)
            inputs.append(e)
        n_fired = 0
        for k, cur in enumerate(inputs):
            u_hat = obs.observe(k, p.state.v)
            assert np.array_equal(u_hat, p.state.u), k
            n_fired += int((p.state.v >= 30.0).sum())
            p.advance(cur)
        assert np.array_equal(obs.observe(len(inputs), p.state.v), p.state.u)
        assert n_fired > 5  # the reset branch (u += d) was exercised

    def test_returns_copy_and_late_join(self):
        obs = observer.UObserver(3, FS)
        u0 = obs.observe(0, np.full(3, -65.0))
        u0[:] = 99.0
        u1 = obs.observe(1, np.array([-60.0, 30.0, -65.0]))
        assert u1.tolist() == pytest.approx([0.1 * (0.2 * -65.0), 0.1 * (0.2 * -65.0), 0.1 * (0.2 * -65.0)])
        u2 = obs.observe(2, np.zeros(3))
        assert u2[1] == pytest.approx(u1[1] + 2.0)  # v[1] = 30 fired: u + d
        late = observer.UObserver(2, FS)
        assert late.observe(7, np.array([-70.0, -60.0])).tolist() == pytest.approx([-14.0, -12.0])
