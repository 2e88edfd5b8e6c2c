"""Unit tests of the science core against the paper's equations.

Expected values are worked out by hand (or from the equations written out
again here), never by calling the code under test.  References are to
Aizawa et al., "Manipulation of Neuronal Network Firing Patterns using
Temporal Deep Unfolding-based MPC":

* (discrete:1)-(discrete:2): the discrete Izhikevich map, reset v <- v - (30 - c),
  u <- u + d whenever v[k] >= 30;
* (I_ij[k]), (def:Svj): the soft synapse S(v) = 1 / (1 + exp(-sigma (v - 20)));
* (cost_first), (cost_last): the MPC stage costs;
* (obj) and Table I: fire counts on [0, T_s) and [T_s, T_e].
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from spikeloop import config, episode, izhikevich as izh, network, objective, observer, plant
from spikeloop.config import ConfigError

FS = izh.IzhikevichParams(a=0.1, b=0.2, c=-65.0, d=2.0, v_peak=30.0, dt=1.0)


def hand_step(v, u, i, a=0.1, b=0.2, c=-65.0, d=2.0, dt=1.0):
    """Scalar (discrete:1)-(discrete:2), written out again."""
    if v < 30.0:
        return v + (0.04 * v * v + 5.0 * v + 140.0 - u + i) * dt, u + a * (b * v - u) * dt
    return v - (30.0 - c), u + d


def hand_s(v, sigma=0.38):
    return 1.0 / (1.0 + math.exp(-sigma * (v - 20.0)))


# --------------------------------------------------------------------------
# izhikevich.py
# --------------------------------------------------------------------------


class TestIzhikevichStep:
    def test_default_params_are_the_papers_fast_spiking(self):
        assert izh.IzhikevichParams() == FS

    def test_subthreshold_step_by_hand(self):
        # 0.04*4225 - 325 + 140 + 13 + 10 = 7 ; a(b v - u) = 0.1(-13 + 13) = 0
        v, u = izh.step(np.array([-65.0]), np.array([-13.0]), np.array([10.0]), FS)
        assert v[0] == pytest.approx(-58.0, abs=1e-12)
        assert u[0] == pytest.approx(-13.0, abs=1e-12)

    def test_resting_fixed_point(self):
        # 0.04 v^2 + 4.8 v + 140 = 0 at v = -70 (rest) and -50 (threshold), u = b v
        for v0 in (-70.0, -50.0):
            v, u = izh.step(np.array(v0), np.array(0.2 * v0), np.array(0.0), FS)
            assert float(v) == pytest.approx(v0, abs=1e-9)
            assert float(u) == pytest.approx(0.2 * v0, abs=1e-12)

    def test_just_below_peak_is_euler_not_reset(self):
        # v = 29.9: 0.04*894.01 + 149.5 + 140 = 325.2604 -> v = 355.1604; u = 0.1*5.98
        v, u = izh.step(np.array(29.9), np.array(0.0), np.array(0.0), FS)
        assert float(v) == pytest.approx(355.1604, abs=1e-9)
        assert float(u) == pytest.approx(0.598, abs=1e-12)

    def test_reset_at_exactly_peak(self):
        # v >= 30 -> v - (30 - c) = 30 - 95 = -65, u + d; the input is ignored
        v, u = izh.step(np.array([30.0]), np.array([5.0]), np.array([100.0]), FS)
        assert v[0] == -65.0 and u[0] == 7.0

    def test_overshoot_fires_again(self):
        # 200 -> 105 (still >= 30: fires again) -> 10 -> Euler
        v, u = np.array([200.0]), np.array([1.0])
        v, u = izh.step(v, u, np.array([0.0]), FS)
        assert (v[0], u[0]) == (105.0, 3.0)
        assert bool(izh.fired(v, FS)[0])
        v, u = izh.step(v, u, np.array([0.0]), FS)
        assert (v[0], u[0]) == (10.0, 5.0)
        assert not bool(izh.fired(v, FS)[0])
        v2, u2 = izh.step(v, u, np.array([0.0]), FS)
        ev, eu = hand_step(10.0, 5.0, 0.0)
        assert v2[0] == pytest.approx(ev) and u2[0] == pytest.approx(eu)

    def test_dt_scales_euler_branch_only(self):
        p = FS._replace(dt=0.5)
        v, u = izh.step(np.array([-65.0, 30.0]), np.array([-13.0, 0.0]), np.array([10.0, 0.0]), p)
        assert v[0] == pytest.approx(-61.5) and u[0] == pytest.approx(-13.0)
        assert v[1] == -65.0 and u[1] == 2.0  # reset does not scale with dt

    def test_other_c_and_d(self):
        p = izh.params_for("chattering")  # c = -50, d = 2
        v, u = izh.step(np.array([45.0]), np.array([1.0]), np.array([0.0]), p)
        assert v[0] == 45.0 - 80.0 and u[0] == 3.0

    @pytest.fixture
    def batch(self):
        rng = np.random.default_rng(7)
        v = rng.uniform(-80.0, 60.0, size=(4, 6))
        v[0, 0], v[1, 1], v[2, 2] = 30.0, 200.0, 29.999
        u = rng.uniform(-15.0, 5.0, size=(4, 6))
        cur = rng.uniform(-5.0, 40.0, size=(4, 6))
        return v, u, cur

    def test_numpy_batch_matches_hand(self, batch):
        v, u, cur = batch
        vn, un = izh.step(v, u, cur, FS)
        assert vn.shape == v.shape and un.shape == u.shape
        for idx in np.ndindex(v.shape):
            ev, eu = hand_step(v[idx], u[idx], cur[idx])
            assert vn[idx] == pytest.approx(ev, rel=1e-12, abs=1e-12)
            assert un[idx] == pytest.approx(eu, rel=1e-12, abs=1e-12)

    def test_broadcast_current_over_batch(self, batch):
        v, u, cur = batch
        vn, _ = izh.step(v, u, cur[0], FS)  # (4, 6) state, (6,) current
        assert vn.shape == (4, 6)
        ev, _ = hand_step(v[3, 4], u[3, 4], cur[0, 4])
        assert vn[3, 4] == pytest.approx(ev)

    def test_torch_matches_numpy(self, batch):
        v, u, cur = batch
        vn, un = izh.step(v, u, cur, FS)
        tv, tu = izh.step(torch.tensor(v), torch.tensor(u), torch.tensor(cur), FS)
        assert isinstance(tv, torch.Tensor) and tv.dtype == torch.float64
        np.testing.assert_allclose(tv.numpy(), vn, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(tu.numpy(), un, rtol=1e-13, atol=1e-12)
        # torch float32 path runs too and agrees loosely
        tv32, _ = izh.step(torch.tensor(v, dtype=torch.float32), torch.tensor(u, dtype=torch.float32),
                           torch.tensor(cur, dtype=torch.float32), FS)
        assert tv32.dtype == torch.float32
        np.testing.assert_allclose(tv32.numpy(), vn, rtol=1e-4, atol=1e-2)

    def test_torch_gradient_wrt_current(self):
        v = torch.tensor([-65.0, 30.0, 120.0], dtype=torch.float64)
        u = torch.zeros(3, dtype=torch.float64)
        cur = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        vn, _ = izh.step(v, u, cur, FS._replace(dt=0.5))
        vn.sum().backward()
        # dv[k+1]/dI[k] = dt below the peak, 0 on the reset branch
        assert cur.grad.tolist() == [0.5, 0.0, 0.0]

    def test_fired_is_v_ge_peak(self):
        assert izh.fired(np.array([29.999, 30.0, 31.0]), FS).tolist() == [False, True, True]


class TestSynapticCurrent:
    """W @ drive for every weight form the plant and the controller's model use."""

    @pytest.fixture
    def w_drive(self):
        rng = np.random.default_rng(11)
        w = np.where(rng.random((6, 6)) < 0.4, rng.choice([15.0, -3.0], size=(6, 6)), 0.0)
        return w, rng.uniform(0.0, 1.0, size=(3, 6))

    def test_numpy_dense_and_csr_one_state_and_batch(self, w_drive):
        import scipy.sparse as sp

        w, drive = w_drive
        want = np.array([[sum(w[i, j] * d[j] for j in range(6)) for i in range(6)] for d in drive])
        csr = sp.csr_matrix(w)
        for ww in (w, csr):
            np.testing.assert_allclose(izh.synaptic_current(ww, drive), want, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(izh.synaptic_current(ww, drive[1]), want[1], rtol=1e-14, atol=1e-14)
        out = np.full(6, 99.0)
        got = izh.synaptic_current(csr, drive[2], out=out)
        assert got is out and np.array_equal(out, csr @ drive[2])
        # a batch on CSR sums each row as the one-state kernel does, bit for bit
        batch = izh.synaptic_current(csr, drive)
        assert all(np.array_equal(batch[b], izh.synaptic_current(csr, drive[b], out=np.empty(6))) for b in range(3))

    def test_torch_dense_and_sparse(self, w_drive):
        w, drive = w_drive
        want = drive @ w.T
        td = torch.tensor(drive)
        ts = torch.tensor(w).to_sparse().coalesce()
        for ww in (torch.tensor(w), torch.tensor(w.T.copy()).T, ts):
            np.testing.assert_allclose(izh.synaptic_current(ww, td).numpy(), want, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(izh.synaptic_current(ww, td[0]).numpy(), want[0], rtol=1e-14, atol=1e-14)


class TestStepU:
    def test_matches_hand_and_step(self):
        v = np.array([-65.0, -40.0, 30.0, 105.0])
        u = np.array([-13.0, 1.0, 4.0, -2.0])
        got = izh.step_u(v, u, FS)
        expect = [hand_step(vi, ui, 0.0)[1] for vi, ui in zip(v, u)]
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-15)
        # u's update does not depend on the current
        _, u_step = izh.step(v, u, np.full(4, 37.0), FS)
        assert np.array_equal(got, u_step)

    def test_torch(self):
        v = torch.tensor([-40.0, 30.0], dtype=torch.float64)
        u = torch.tensor([1.0, 4.0], dtype=torch.float64)
        got = izh.step_u(v, u, FS)
        assert got.tolist() == pytest.approx([1.0 + 0.1 * (-8.0 - 1.0), 6.0])


class TestSigmoidDrive:
    syn = izh.SoftSynapse()

    def test_defaults_are_the_papers(self):
        assert self.syn.sigma == 0.38 and self.syn.v_half == 20.0

    def test_values(self):
        assert float(izh.sigmoid_drive(np.array(20.0), self.syn)) == 0.5
        s_rest = float(izh.sigmoid_drive(np.array(-65.0), self.syn))
        assert s_rest == pytest.approx(1.0 / (1.0 + math.exp(0.38 * 85.0)), rel=1e-12)
        assert 1e-15 < s_rest < 1e-13  # ~9.4e-15: a resting neuron sends ~nothing
        assert float(izh.sigmoid_drive(np.array(30.0), self.syn)) == pytest.approx(hand_s(30.0))
        assert float(izh.sigmoid_drive(np.array(300.0), self.syn)) == pytest.approx(1.0)

    def test_v_half_and_sigma_used(self):
        syn = izh.SoftSynapse(sigma=1.0, v_half=0.0)
        assert float(izh.sigmoid_drive(np.array(1.0), syn)) == pytest.approx(1 / (1 + math.exp(-1.0)))

    def test_numpy_torch_agree(self):
        v = np.linspace(-100.0, 150.0, 101)
        a = izh.sigmoid_drive(v, self.syn)
        b = izh.sigmoid_drive(torch.tensor(v), self.syn)
        assert isinstance(b, torch.Tensor)
        np.testing.assert_allclose(b.numpy(), a, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(a, [hand_s(x) for x in v], rtol=1e-12)

    def test_numpy_no_warning_for_very_negative_v(self):
        v = np.array([-1e4, -1e6, -np.inf, 1e6])
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                s = izh.sigmoid_drive(v, self.syn)
        assert s.tolist() == [0.0, 0.0, 0.0, 1.0]
        assert np.all(np.isfinite(s))


class TestParamsFor:
    # Izhikevich (2003), Fig. 2
    @pytest.mark.parametrize(
        "name, abcd",
        [
            ("regular_spiking", (0.02, 0.2, -65.0, 8.0)),
            ("intrinsically_bursting", (0.02, 0.2, -55.0, 4.0)),
            ("chattering", (0.02, 0.2, -50.0, 2.0)),
            ("fast_spiking", (0.1, 0.2, -65.0, 2.0)),
            ("low_threshold_spiking", (0.02, 0.25, -65.0, 2.0)),
        ],
    )
    def test_named_types(self, name, abcd):
        p = izh.params_for(name)
        assert (p.a, p.b, p.c, p.d) == abcd
        assert p.v_peak == 30.0 and p.dt == 1.0

    def test_overrides_and_none_ignored(self):
        p = izh.params_for("fast_spiking", v_peak=25.0, dt=0.5, c=-60.0, d=None)
        assert p == izh.IzhikevichParams(0.1, 0.2, -60.0, 2.0, 25.0, 0.5)

    def test_unknown_type(self):
        with pytest.raises(KeyError):
            izh.params_for("bursting_unicorn")


# --------------------------------------------------------------------------
# network.py
# --------------------------------------------------------------------------


def cfg_sizes(sizes=(5, 5, 5), **net):
    return config.from_dict({"network": {"module_sizes": list(sizes), **net}})


@pytest.fixture(scope="module")
def n15():
    return config.load("paper-n15")


@pytest.fixture(scope="module")
def n30():
    return config.load("paper-n30")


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


# --------------------------------------------------------------------------
# objective.py
# --------------------------------------------------------------------------


class TestFireCounts:
    def test_hand_trajectory(self, n15):
        ks, ke = n15.switch_step, n15.n_steps
        assert (ks, ke) == (10, 20)
        v = np.full((ke + 2, 15), -65.0)  # one extra row past T_e, must be ignored
        v[0, 5] = 30.0  # V1, k = 0            -> I1
        v[3, 7] = 45.0  # V1                   -> I1
        v[9, 8] = 31.0  # V1, k = T_s - 1      -> I1
        v[9, 12] = 30.0  # V2, k = T_s - 1     -> I1
        v[10, 6] = 40.0  # V1, k = T_s         -> I2
        v[15, 7] = 29.999  # below peak: no fire
        v[20, 14] = 30.0  # V2, k = T_e (inclusive) -> I2
        v[12, 10] = 100.0  # V2                 -> I2
        v[20, 0] = 50.0  # V_ctrl: never counted
        v[21, 5] = v[21, 10] = 50.0  # past T_e: not counted
        f = objective.fire_counts(v, n15, np.arange(5, 10), np.arange(10, 15))
        assert f.as_dict() == {"v1_i1": 3, "v2_i1": 1, "v1_i2": 1, "v2_i2": 2}
        assert f.objective == (3 - 1) + (2 - 1)
        assert f.success is True  # 3 >= 2*1 in I1 and 2 >= 2*1 in I2 (a tie at 2x)

    def test_row_count_exact(self, n15):
        v = np.full((21, 15), -65.0)
        v[:, 5] = 30.0  # V1 fires every step 0..20
        f = objective.fire_counts(v, n15, np.arange(5, 10), np.arange(10, 15))
        assert (f.v1_i1, f.v1_i2) == (10, 11)  # [0, 10) has 10 steps, [10, 20] has 11


class TestFires:
    def test_objective(self):
        assert objective.Fires(8, 2, 4, 16).objective == (8 - 2) + (16 - 4)  # Table I a: 18
        assert objective.Fires(12, 6, 2, 23).objective == 27  # Table I b
        assert objective.Fires(0, 3, 5, 0).objective == -8

    @pytest.mark.parametrize(
        "counts, ok",
        [
            ((8, 2, 4, 16), True),  # Table I a
            ((12, 6, 2, 23), True),  # Table I b: exactly 2x in I1 counts
            ((2, 1, 1, 2), True),  # ties at exactly 2x in both intervals
            ((1, 0, 0, 1), True),
            ((0, 0, 0, 0), False),  # a silent network is not a success
            ((0, 0, 0, 5), False),  # V1 never fires in I1
            ((5, 0, 0, 0), False),  # V2 never fires in I2
            ((3, 2, 0, 5), False),  # 3 < 2*2
            ((4, 2, 3, 5), False),  # 5 < 2*3
            ((5, 5, 5, 5), False),
        ],
    )
    def test_success(self, counts, ok):
        assert objective.Fires(*counts).success is ok


def _traj():
    # neurons 0, 1 in V1; 2, 3 in V2; neuron 1 (V1) and 3 (V2) fire at k = 0
    return np.array(
        [
            [-60.0, 30.0, -50.0, 35.0],
            [-40.0, -65.0, -55.0, -60.0],
            [10.0, -60.0, -45.0, -50.0],
        ]
    )


V1_IDX, V2_IDX = np.array([0, 1]), np.array([2, 3])


class TestStageCost:
    # amp = 30 - c = 95
    # first phase (cost_first):
    #  k=0: V1: (95 - 20) + 0 (fired) = 75 ; V2: |-5| + |-95| = 100      -> 175
    #  k=1: V1: (95 - 50) + (95 - 5) = 135 ; V2: |10| + |10| = 20        -> 155
    # last phase (cost_last):
    #  k=0: V1: |20| + |-95| = 115 ; V2: (95 + 5) + 0 (fired) = 100      -> 215
    #  k=1: V1: |50| + |5| = 55 ; V2: (95 - 10) + (95 - 10) = 170        -> 225
    EXPECT = {True: (175.0, 155.0), False: (215.0, 225.0)}

    @pytest.mark.parametrize("target_v1", [True, False])
    def test_numpy_by_hand(self, target_v1):
        v = _traj()
        for k in range(2):
            got = objective.stage_cost(v[k], v[k + 1], target_v1, V1_IDX, V2_IDX, 30.0, -65.0)
            assert float(got) == pytest.approx(self.EXPECT[target_v1][k], abs=1e-12)
        # the horizon sum, as in the paper's sum over k
        total = sum(
            float(objective.stage_cost(v[k], v[k + 1], target_v1, V1_IDX, V2_IDX, 30.0, -65.0)) for k in range(2)
        )
        assert total == pytest.approx(330.0 if target_v1 else 440.0)

    @pytest.mark.parametrize("target_v1", [True, False])
    def test_batch_axis_and_torch(self, target_v1):
        v = _traj()
        vb, vnb = v[:2], v[1:]  # (batch=2, 4): row b is stage k=b
        got = objective.stage_cost(vb, vnb, target_v1, V1_IDX, V2_IDX, 30.0, -65.0)
        assert got.shape == (2,)
        np.testing.assert_allclose(got, self.EXPECT[target_v1])
        tv = torch.tensor(vb)
        tvn = torch.tensor(vnb, requires_grad=True)
        tgot = objective.stage_cost(tv, tvn, target_v1, V1_IDX, V2_IDX, 30.0, -65.0)
        assert isinstance(tgot, torch.Tensor) and tgot.dtype == torch.float64
        np.testing.assert_allclose(tgot.detach().numpy(), self.EXPECT[target_v1])
        tgot.sum().backward()
        g = tvn.grad.numpy()
        drive, quiet = (V1_IDX, V2_IDX) if target_v1 else (V2_IDX, V1_IDX)
        # drive term: d/dv_next (95 - dv) = -1, except a fired neuron (delta = 1) -> 0
        fired = vb >= 30.0
        for b in range(2):
            for i in drive:
                assert g[b, i] == (0.0 if fired[b, i] else -1.0)
            for i in quiet:
                assert g[b, i] == np.sign(vnb[b, i] - vb[b, i])

    def test_fired_neuron_term_removed_only_in_drive(self):
        # a single fired V1 neuron: drive term vanishes, but as a V1 'quiet'
        # neuron its |dv| = 95 still counts
        v, vn = np.array([30.0, -65.0]), np.array([-65.0, -65.0])
        a, b = np.array([0]), np.array([1])
        assert float(objective.stage_cost(v, vn, True, a, b, 30.0, -65.0)) == 0.0
        assert float(objective.stage_cost(v, vn, False, a, b, 30.0, -65.0)) == 95.0 + 95.0

    def test_schedule_paper_case(self, n15):
        ks = n15.switch_step
        t = objective.targets_v1(np.arange(n15.n_steps), ks)
        assert t.tolist() == [True] * 10 + [False] * 10

    def test_long_run_schedule_repeats_and_objective_follows_it(self):
        # runs past 2*T_s repeat the schedule; the fire counts pool the phases
        cfg = config.load("paper-n15", ["task.t_e=40"])
        ks, ke = cfg.switch_step, cfg.n_steps
        t = objective.targets_v1(np.arange(ke + 1), ks, ke)
        assert t.tolist() == ([True] * ks + [False] * ks) * 2 + [False]
        v = np.full((ke + 1, cfg.network.module_sizes[0] * 3), -65.0)
        v[25, 5] = 30.0  # a V1 fire in the third phase, where V1 is targeted
        v[35, 10] = 30.0  # a V2 fire in the fourth phase
        v[ke, 10] = 30.0  # the closing step belongs to the last (V2) phase
        f = objective.fire_counts(v, cfg, np.arange(5, 10), np.arange(10, 15))
        assert (f.v1_i1, f.v2_i1, f.v1_i2, f.v2_i2) == (1, 0, 0, 2)


# --------------------------------------------------------------------------
# config.py
# --------------------------------------------------------------------------


class TestConfig:
    def test_presets(self, n15, n30):
        assert {"paper-n15", "paper-n30"} <= set(config.preset_names())
        assert n15.name == "paper-n15" and n30.name == "paper-n30"
        assert n15.network.ctrl == (0, 1, 2, 3, 4)
        assert n15.network.inhibitory == (6, 9, 13)
        assert n15.neuron.type == "fast_spiking" and n15.neuron.dt == 1.0
        assert n15.synapse.model == "soft" and n15.synapse.sigma == 0.38
        assert (n15.task.t_s, n15.task.t_e) == (10.0, 20.0)
        assert n15.controller.horizon == 10  # paper: T = 10
        assert n15.init.steps == 10  # 10 ms of random current at dt = 1
        assert n30.network.p_out == 0.04 and n30.network.inhibitory == (3, 4, 6, 20, 26, 27)

    def test_set_overrides(self):
        cfg = config.load("paper-n15", ["synapse.model=hard", "task.t_e=40"])
        assert cfg.synapse.model == "hard"
        assert cfg.task.t_e == 40.0 and isinstance(cfg.task.t_e, float)
        assert cfg.n_steps == 40 and cfg.switch_step == 10
        cfg = config.load("paper-n15", ["network.inhibitory=[1, 2]", "controller.incremental=false",
                                        "synapse.tau=3", "neuron.c=-60"])
        assert cfg.network.inhibitory == (1, 2)
        assert cfg.controller.incremental is False
        assert cfg.synapse.tau == 3 and cfg.neuron.c == -60.0
        assert izh.params_from(cfg).c == -60.0 and izh.params_from(cfg).a == 0.1
        # later overrides win
        assert config.load("paper-n15", ["task.t_e=30", "task.t_e=50"]).task.t_e == 50.0

    def test_dt_derived_steps(self):
        cfg = config.load("paper-n15", ["neuron.dt=0.5"])
        assert (cfg.switch_step, cfg.n_steps) == (20, 40)

    @pytest.mark.parametrize(
        "override, fragment",
        [
            ("bogus.x=1", "unknown config section"),
            ("network.bogus=1", "unknown field"),
            ("task.t_e=abc", "task.t_e"),
            ("synapse.tau=1.5", "synapse.tau"),
            ("controller.incremental=maybe", "controller.incremental"),
            ("network.ctrl=5", "network.ctrl"),
            ("synapse.model=medium", "synapse.model"),
            ("task.t_s=30", "t_s < t_e"),
            ("network.p_in=1.5", "network.p_in"),
            ("network.v2=[10, 11, 12, 13, 15]", "partition"),
            ("network.v2=[9, 10, 11, 12, 13, 14]", "partition"),
            ("network.v1=[]", "must all be given"),
            ("network.inhibitory=[15]", "network.inhibitory"),
            ("neuron.type=bogus", "neuron.type"),
            ("neuron.dt=0", "neuron.dt"),
            ("clock.mode=fast", "clock.mode"),
            ("controller.horizon=0", "controller.horizon"),
            ("controller.u_min=50", "u_min"),
            ("init.distribution=cauchy", "init.distribution"),
            ("t_e=40", "section.field"),
            ("task.t_e", "FIELD=VALUE"),
        ],
    )
    def test_errors(self, override, fragment):
        with pytest.raises(ConfigError) as exc:
            config.load("paper-n15", [override])
        assert fragment in str(exc.value), str(exc.value)

    def test_module_sizes_errors(self):
        with pytest.raises(ConfigError, match="module_sizes"):
            config.from_dict({"network": {"module_sizes": [5, 0, 5]}})
        with pytest.raises(ConfigError):
            config.from_dict({"network": {"module_sizes": [5, 5]}})

    def test_duplicate_index_in_module_is_not_a_partition(self):
        with pytest.raises(ConfigError, match="partition"):
            config.load("paper-n15", ["network.ctrl=[0, 0, 1, 2, 3, 4]"])

    def test_unknown_preset_and_file(self, tmp_path):
        with pytest.raises(ConfigError, match="unknown preset"):
            config.load("paper-n999")
        with pytest.raises(ConfigError, match="not found"):
            config.load(str(tmp_path / "missing.toml"))
        bad = tmp_path / "bad.toml"
        bad.write_text("[network\n")
        with pytest.raises(ConfigError, match="invalid TOML"):
            config.load(str(bad))
        good = tmp_path / "mine.toml"
        good.write_text('[network]\nmodule_sizes = [3, 4, 5]\n[task]\nt_s = 5\nt_e = 12\n')
        cfg = config.load(str(good))
        assert cfg.name == "mine" and cfg.network.module_sizes == (3, 4, 5) and cfg.n_steps == 12

    def test_config_error_is_value_error(self):
        assert issubclass(ConfigError, ValueError)

    @pytest.mark.parametrize(
        "spec, overrides",
        [("paper-n15", []), ("paper-n30", []), ("paper-n15", ["synapse.model=hard", "task.t_e=40", "neuron.a=0.05"])],
    )
    def test_json_round_trip(self, spec, overrides):
        cfg = config.load(spec, overrides)
        back = config.from_json(cfg.to_json())
        assert back == cfg
        assert back.to_json() == cfg.to_json()
        assert json.loads(cfg.to_json())["network"]["ctrl"] == list(cfg.network.ctrl)

    def test_json_round_trip_defaults(self):
        cfg = cfg_sizes((4, 4, 4))
        assert cfg.network.inhibitory is None
        assert config.from_json(cfg.to_json()) == cfg


# --------------------------------------------------------------------------
# plant.py and observer.py
# --------------------------------------------------------------------------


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


# --------------------------------------------------------------------------
# episode.py
# --------------------------------------------------------------------------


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


@pytest.mark.parametrize("t_e", [20.0, 47.0])
def test_fire_counter_equals_fire_counts(t_e):
    cfg = config.load("paper-n15", [f"task.t_e={t_e}"])
    rng = np.random.default_rng(3)
    v = rng.choice([-65.0, 30.0, 120.0], p=[0.7, 0.2, 0.1], size=(cfg.n_steps + 1, 15))
    v1, v2 = np.arange(5, 10), np.arange(10, 15)
    counter = objective.FireCounter(cfg, v1, v2)
    for k, row in enumerate(v):
        counter.add(k, row)
    counter.add(cfg.n_steps + 1, np.full(15, 50.0))  # past T_e: ignored, as fire_counts ignores it
    assert counter.fires == objective.fire_counts(v, cfg, v1, v2)
    assert counter.fires.v1_i1 + counter.fires.v1_i2 > 0

