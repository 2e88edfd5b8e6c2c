"""One in-process closed loop (spikeloop/episode.py) with the baseline controllers."""

from __future__ import annotations

import numpy as np

from spikeloop import config, episode, network, plant


class TestEpisode:
    def test_none_is_deterministic_and_starts_after_init(self, n15):
        a, b = episode.run(n15, 0, "none"), episode.run(n15, 0, "none")
        assert a.v.shape == (21, 15) and a.i_ctrl.shape == (20, 5)
        assert np.array_equal(a.v, b.v) and np.all(a.i_ctrl == 0.0)
        assert a.fires == b.fires
        # v[0] is the state after init: v = c, u = 0, 10 steps of seeded random current
        net = network.generate(n15, 0)
        p = plant.Plant(n15, net)
        for cur in p.init_currents(0):
            p.advance(cur)
        assert np.array_equal(a.v[0], p.state.v)
        for k in range(20):
            p.advance(np.zeros(15))
            assert np.array_equal(a.v[k + 1], p.state.v)
        assert not np.array_equal(a.v, episode.run(n15, 1, "none").v)

    def test_fires_recomputed_by_hand(self, n15):
        ep = episode.run(n15, 0, "constant")
        f = ep.v >= 30.0
        assert ep.fires.v1_i1 == int(f[:10, 5:10].sum())
        assert ep.fires.v2_i1 == int(f[:10, 10:15].sum())
        assert ep.fires.v1_i2 == int(f[10:21, 5:10].sum())
        assert ep.fires.v2_i2 == int(f[10:21, 10:15].sum())
        assert ep.objective == ep.fires.objective and ep.success == ep.fires.success

    def test_constant_stimulates(self, n15):
        for seed in (0, 1):
            none = episode.run(n15, seed, "none")
            const = episode.run(n15, seed, "constant")
            assert np.all(const.i_ctrl == 20.0)
            ctrl_none = int((none.v[:, :5] >= 30).sum())
            ctrl_const = int((const.v[:, :5] >= 30).sum())
            assert ctrl_const > ctrl_none
            assert ctrl_const >= 5  # 20 units into a resting FS neuron fires it within a few ms

    def test_constant_clipped_to_bounds(self):
        cfg = config.load("paper-n15", ["controller.constant=100", "controller.u_max=40"])
        assert np.all(episode.run(cfg, 0, "constant").i_ctrl == 40.0)

    def test_random_seeded(self, n15):
        a, b = episode.run(n15, 2, "random"), episode.run(n15, 2, "random")
        assert np.array_equal(a.i_ctrl, b.i_ctrl) and np.array_equal(a.v, b.v)
        assert a.i_ctrl.min() >= 0.0 and a.i_ctrl.max() <= 40.0
        assert not np.array_equal(a.i_ctrl, episode.run(n15, 3, "random").i_ctrl)
