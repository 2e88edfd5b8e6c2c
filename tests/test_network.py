"""Modular networks (spikeloop/network.py): the stochastic block model, weights, serialisation, reachability."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from spikeloop import network

from .by_hand import cfg_sizes


class TestNetwork:
    def test_paper_presets_modules_and_inhibitory(self, n15, n30):
        net = network.generate(n15, 0)
        assert net.n == 15
        assert net.ctrl.tolist() == [0, 1, 2, 3, 4]
        assert net.v1.tolist() == [5, 6, 7, 8, 9]
        assert net.v2.tolist() == [10, 11, 12, 13, 14]
        assert np.flatnonzero(net.inhibitory).tolist() == [6, 9, 13]
        assert net.module_of.tolist() == [0] * 5 + [1] * 5 + [2] * 5
        assert (n15.network.p_in, n15.network.p_out) == (0.5, 1 / 8)
        net = network.generate(n30, 0)
        assert net.n == 30
        assert net.ctrl.tolist() == list(range(10))
        assert net.v1.tolist() == list(range(10, 20))
        assert net.v2.tolist() == list(range(20, 30))
        assert np.flatnonzero(net.inhibitory).tolist() == [3, 4, 6, 20, 26, 27]
        assert (n30.network.p_in, n30.network.p_out) == (0.5, 1 / 25)
        # the explicit inhibitory set does not change with the seed
        assert np.flatnonzero(network.generate(n30, 5).inhibitory).tolist() == [3, 4, 6, 20, 26, 27]
        for cfg in (n15, n30):
            assert (cfg.network.i_ex, cfg.network.i_in) == (15.0, -3.0)

    def test_no_self_loops_no_duplicates_in_range(self, n15):
        for seed in range(50):
            net = network.generate(n15, seed)
            assert not np.any(net.src == net.dst)
            pairs = set(zip(net.src.tolist(), net.dst.tolist()))
            assert len(pairs) == net.n_edges
            assert net.src.min() >= 0 and net.dst.max() < net.n
            assert np.all(np.diag(net.weights) == 0)

    def test_sbm_edge_frequencies(self, n15):
        """Pooled over 200 seeds, within ~ p_in, between ~ p_out, and the two
        directions of a pair are drawn independently (reciprocal ~ p^2)."""
        seeds = 200
        adj = np.zeros((seeds, 15, 15), dtype=bool)  # adj[s, dst, src]
        for s in range(seeds):
            net = network.generate(n15, s)
            adj[s, net.dst, net.src] = True
        mod = np.repeat([0, 1, 2], 5)
        same = (mod[:, None] == mod[None, :]) & ~np.eye(15, dtype=bool)
        diff = mod[:, None] != mod[None, :]
        for mask, p in ((same, 0.5), (diff, 0.125)):
            trials = seeds * mask.sum()
            freq = adj[:, mask].mean()
            se = math.sqrt(p * (1 - p) / trials)
            assert abs(freq - p) < 5 * se, (freq, p, se)
        # directed: reciprocal within-module pairs occur at ~ p_in^2, not p_in
        recip = (adj & adj.transpose(0, 2, 1))[:, same].mean()
        se = math.sqrt(0.25 * 0.75 / (seeds * same.sum()))
        assert abs(recip - 0.25) < 6 * se
        # and one-way edges do exist
        assert (adj & ~adj.transpose(0, 2, 1)).any()

    def test_n30_between_module_frequency(self, n30):
        seeds, hits, trials = 100, 0, 0
        mod = np.repeat([0, 1, 2], 10)
        for s in range(seeds):
            net = network.generate(n30, s)
            hits += int(np.sum(mod[net.dst] != mod[net.src]))
            trials += 30 * 20
        p = 1 / 25
        assert abs(hits / trials - p) < 5 * math.sqrt(p * (1 - p) / trials)

    def test_seed_determinism(self, n15):
        a, b = network.generate(n15, 3), network.generate(n15, 3)
        assert np.array_equal(a.src, b.src) and np.array_equal(a.dst, b.dst)
        assert a.fingerprint() == b.fingerprint()
        others = [network.generate(n15, s) for s in range(4, 9)]
        assert all(
            not (o.n_edges == a.n_edges and np.array_equal(o.src, a.src) and np.array_equal(o.dst, a.dst))
            for o in others
        )
        assert len({o.fingerprint() for o in others} | {a.fingerprint()}) == 6

    def test_inhibitory_fraction_when_not_given(self):
        cfg = cfg_sizes((10, 10, 10))
        assert cfg.network.inhibitory is None and cfg.network.inhibitory_fraction == 0.2
        sets = []
        for s in range(10):
            net = network.generate(cfg, s)
            assert int(net.inhibitory.sum()) == 6  # 20 % of 30
            sets.append(tuple(np.flatnonzero(net.inhibitory)))
        assert len(set(sets)) > 1  # drawn per seed
        assert tuple(np.flatnonzero(network.generate(cfg, 0).inhibitory)) == sets[0]
        half = cfg_sizes((10, 10, 10), inhibitory_fraction=0.5)
        assert int(network.generate(half, 1).inhibitory.sum()) == 15
        none = cfg_sizes((10, 10, 10), inhibitory_fraction=0.0)
        assert not network.generate(none, 1).inhibitory.any()

    def test_module_sizes_numbering(self):
        net = network.generate(cfg_sizes((2, 3, 4)), 0)
        assert net.ctrl.tolist() == [0, 1] and net.v1.tolist() == [2, 3, 4]
        assert net.v2.tolist() == [5, 6, 7, 8] and net.n == 9

    def test_weights_by_presynaptic_type(self, n15):
        for seed in range(5):
            net = network.generate(n15, seed)
            expect = np.zeros((15, 15))
            for j, i in zip(net.src, net.dst):  # edge j -> i
                expect[i, j] = -3.0 if j in (6, 9, 13) else 15.0
            assert np.array_equal(net.weights, expect)
            # every nonzero column of an inhibitory neuron is negative
            assert np.all(net.weights[:, [6, 9, 13]] <= 0)
            assert np.all(net.weights[:, [0, 1, 2, 3, 4, 5, 7, 8, 10, 11, 12, 14]] >= 0)

    def test_dict_round_trip_and_fingerprint(self, n30):
        net = network.generate(n30, 11)
        d = net.to_dict()
        back = network.Network.from_dict(json.loads(json.dumps(d)))
        assert back.n == net.n and back.i_ex == 15.0 and back.i_in == -3.0
        for f in ("ctrl", "v1", "v2", "inhibitory", "src", "dst"):
            assert np.array_equal(getattr(back, f), getattr(net, f)), f
        assert np.array_equal(back.weights, net.weights)
        fp = net.fingerprint()
        assert back.fingerprint() == fp
        assert len(fp) == 16 and all(ch in "0123456789abcdef" for ch in fp)
        d2 = dict(d, edges=d["edges"][1:])
        assert network.Network.from_dict(d2).fingerprint() != fp

    @pytest.mark.slow  # starts a process
    def test_fingerprint_stable_across_processes(self, n15):
        code = (
            "from spikeloop import config, network;"
            "print(network.generate(config.load('paper-n15'), 2).fingerprint())"
        )
        env = dict(os.environ, PYTHONHASHSEED="12345")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        assert out.stdout.strip() == network.generate(n15, 2).fingerprint()

    def test_in_degree_probabilities(self):
        # k = 8 expected inputs, a quarter of them from the other two modules
        cfg = cfg_sizes((20, 20, 20), in_degree=8.0, out_fraction=0.25)
        p_in, p_out = network.edge_probabilities(cfg.network, [20, 20, 20])
        assert p_in == pytest.approx(8 * 0.75 / 19)
        assert p_out == pytest.approx(8 * 0.25 / 40)
        assert p_in * 19 + p_out * 40 == pytest.approx(8.0)
        deg_sum = deg_out = count = 0
        mod = np.repeat([0, 1, 2], 20)
        for s in range(60):
            net = network.generate(cfg, s)
            deg_sum += net.n_edges
            deg_out += int(np.sum(mod[net.src] != mod[net.dst]))
            count += net.n
        mean = deg_sum / count
        # per-node variance <= 19 p_in (1 - p_in) + 40 p_out (1 - p_out) < 6
        assert abs(mean - 8.0) < 5 * math.sqrt(6.0 / count)
        assert abs(deg_out / count - 2.0) < 5 * math.sqrt(2.0 / count)
        # in_degree = 0 keeps the given probabilities
        assert network.edge_probabilities(cfg_sizes().network, [5, 5, 5]) == (0.5, 0.125)

    def test_zero_probability_gives_no_edges(self):
        net = network.generate(cfg_sizes(p_in=0.0, p_out=0.0), 0)
        assert net.n_edges == 0 and not net.weights.any()
        full = network.generate(cfg_sizes(p_in=1.0, p_out=1.0), 0)
        assert full.n_edges == 15 * 14
