"""The discrete Izhikevich map (spikeloop/izhikevich.py) against the paper's equations, worked out by hand."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from spikeloop import izhikevich as izh

from .by_hand import FS, hand_s, hand_step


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
