"""The plant's fast paths against the plain reference step.

Reference: ``izh.sigmoid_drive`` / the hard tau window, ``W @ drive`` and
``izh.step`` -- the textbook loop.  Run on the CSR matrix it must give the
sparse path's results bit for bit; run on the dense matrix (the paper presets'
path) the same spikes and potentials within rounding of the synaptic sum.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from spikeloop import config, izhikevich as izh, network, plant

STEPS = 300


def scale_cfg(model: str, tau: int = 1, sizes=(200, 200, 200)):
    return config.load(
        "scale-1k",
        [f"network.module_sizes={list(sizes)}", f"synapse.model={model}", f"synapse.tau={tau}"],
    )


def drive_schedule(net, seed: int, steps: int = STEPS) -> np.ndarray:
    """Bursts of strong input into V_ctrl and weaker noise everywhere, so neurons fire often."""
    rng = np.random.default_rng(seed)
    ext = rng.uniform(0.0, 4.0, size=(steps, net.n))
    on = (np.arange(steps) // 20) % 2 == 0
    ext[np.ix_(on, net.ctrl)] += rng.uniform(0.0, 40.0, size=(int(on.sum()), net.ctrl.size))
    return ext


def reference_run(cfg, net, w, ext: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, syn = izh.params_from(cfg), izh.synapse_from(cfg)
    tau = cfg.synapse.tau
    v, u = np.full(net.n, p.c), np.zeros(net.n)
    last = np.full(net.n, -(10**9))
    vs, us = [v], [u]
    for k, e in enumerate(ext):
        last = np.where(izh.fired(v, p), k, last)
        if cfg.synapse.model == "hard":
            drive = (k - last < tau).astype(np.float64)
        else:
            drive = izh.sigmoid_drive(v, syn)
        v, u = izh.step(v, u, w @ drive + e, p)
        vs.append(v)
        us.append(u)
    return np.array(vs), np.array(us)


def fast_run(pl: plant.Plant, ext: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vs, us = [pl.state.v.copy()], [pl.state.u.copy()]
    for e in ext:
        pl.advance(e)
        vs.append(pl.state.v.copy())
        us.append(pl.state.u.copy())
    return np.array(vs), np.array(us)


CASES = [("soft", 1), ("hard", 1), ("hard", 3)]


@pytest.mark.parametrize("model,tau", CASES)
def test_sparse_path_is_bit_identical_to_the_csr_reference(model, tau):
    cfg = scale_cfg(model, tau)
    net = network.generate(cfg, 1)
    ext = drive_schedule(net, 2)
    pl = plant.Plant(cfg, net)
    assert pl.sparse
    v, u = fast_run(pl, ext)
    rv, ru = reference_run(cfg, net, sp.csr_matrix(net.weights), ext)
    assert np.array_equal(v, rv) and np.array_equal(u, ru)
    assert (v >= cfg.neuron.v_peak).sum() > 500  # the runs were not silent


def sync(dst: plant.Plant, src: plant.Plant) -> None:
    st = src.state
    dst.state = plant.PlantState(st.k, st.v.copy(), st.u.copy(), st.last_fire.copy())


# One step from the same state: the two row orders round the synaptic sum
# (~10 terms of at most |I_ex| = 15) differently by a few ulps, i.e. < 1e-12.
ONE_STEP_ATOL = 1e-12


@pytest.mark.parametrize("model,tau", CASES)
def test_sparse_path_matches_the_dense_reference(model, tau):
    """Dense BLAS sums a row in another order than CSR.  A free run of the soft
    network is chaotic and amplifies that rounding into different spikes within
    a few hundred steps, so each step starts both paths from the reference
    state: same spikes, u bit-identical (it does not see the current), v within
    rounding.  The hard synapse's weights are small integers, so its sums are
    exact in any order and the free run must be bit-identical."""
    cfg = scale_cfg(model, tau)
    net = network.generate(cfg, 3)
    ext = drive_schedule(net, 4)
    ref, fast = plant.Plant(cfg, net, sparse=False), plant.Plant(cfg, net)
    assert isinstance(ref.w, np.ndarray) and fast.sparse
    peak, worst, fired = cfg.neuron.v_peak, 0.0, 0
    for k, e in enumerate(ext):
        if model == "soft":
            sync(fast, ref)
        np.testing.assert_allclose(fast.internal_current(), ref.internal_current(), rtol=0, atol=ONE_STEP_ATOL)
        ref.advance(e)
        fast.advance(e)
        assert np.array_equal(fast.state.v >= peak, ref.state.v >= peak), k
        assert np.array_equal(fast.state.u, ref.state.u), k
        assert np.array_equal(fast.state.last_fire, ref.state.last_fire), k
        worst = max(worst, float(np.abs(fast.state.v - ref.state.v).max()))
        fired += int((ref.state.v >= peak).sum())
    assert worst <= ONE_STEP_ATOL
    if model == "hard":
        assert worst == 0.0
    assert fired > 500


@pytest.mark.parametrize("model", ["soft", "hard"])
def test_paths_agree_on_a_preset_through_the_public_api(model):
    cfg = config.load("scale-1k", [f"synapse.model={model}"])
    net = network.generate(cfg, 0)
    fast, ref = plant.Plant(cfg, net), plant.Plant(cfg, net, sparse=False)
    assert fast.sparse and not ref.sparse
    rng = np.random.default_rng(0)
    for pl in (fast, ref):
        for cur in pl.init_currents(5):
            pl.advance(cur)
    for k in range(200):
        i_ctrl = rng.uniform(0.0, 40.0, net.ctrl.size) if k % 40 < 20 else np.zeros(net.ctrl.size)
        sync(fast, ref)
        fast.apply_control(i_ctrl)
        ref.apply_control(i_ctrl)
        assert np.array_equal(fast.state.v >= 30.0, ref.state.v >= 30.0), k
        np.testing.assert_allclose(fast.state.v, ref.state.v, rtol=0, atol=ONE_STEP_ATOL)
        assert fast.state.k == ref.state.k


def test_internal_current_is_a_copy_and_state_may_be_replaced():
    cfg = scale_cfg("soft")
    net = network.generate(cfg, 0)
    pl = plant.Plant(cfg, net)
    a = pl.internal_current()
    a[:] = 1e9
    assert not np.array_equal(pl.internal_current(), a)
    # callers (and tests) assign new state arrays; the step must use them
    rng = np.random.default_rng(7)
    pl.state.v = rng.uniform(-70.0, 40.0, net.n)
    pl.state.u = rng.uniform(-14.0, 3.0, net.n)
    v0, u0 = pl.state.v.copy(), pl.state.u.copy()
    ext = rng.uniform(0.0, 5.0, net.n)
    want_i = sp.csr_matrix(net.weights) @ izh.sigmoid_drive(v0, pl.syn)
    pl.advance(ext)
    wv, wu = izh.step(v0, u0, want_i + ext, pl.p)
    assert np.array_equal(pl.state.v, wv) and np.array_equal(pl.state.u, wu)


def test_apply_control_only_touches_ctrl_on_the_sparse_path():
    cfg = scale_cfg("soft")
    net = network.generate(cfg, 0)
    a, b = plant.Plant(cfg, net), plant.Plant(cfg, net)
    a.apply_control(np.full(net.ctrl.size, 7.0))
    a.apply_control(np.zeros(net.ctrl.size))  # the reused input buffer must not keep the 7s
    ext = np.zeros(net.n)
    ext[net.ctrl] = 7.0
    b.advance(ext)
    b.advance(np.zeros(net.n))
    assert np.array_equal(a.state.v, b.state.v) and np.array_equal(a.state.u, b.state.u)


def test_every_size_takes_the_csr_path():
    # the order the controller's exact model sums in (tests/test_mpc.py: bit for bit over 300 steps)
    for name in ("paper-n15", "paper-n30"):
        cfg = config.load(name)
        assert plant.Plant(cfg, network.generate(cfg, 0)).sparse
