"""Identification of the network and its neurons from a recording (spikeloop.identify)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spikeloop import config, episode, identify, izhikevich as izh, model as mdl, network, plant

EXPLORE = ["task.t_e=400", "task.t_s=200"]
NOISY = ["noise.current_std=1.0", "noise.v_std=0.5", "neuron.jitter=0.1"]


def small_cfg(extra=()):
    # 9 neurons, every one reached from V_ctrl, so every edge is identifiable
    return config.load("paper-n15", [
        "network.ctrl=[0, 1, 2]", "network.v1=[3, 4, 5]", "network.v2=[6, 7, 8]", "network.inhibitory=[4, 7]",
        "network.p_in=0.8", "network.p_out=0.3", *EXPLORE, *extra,
    ])


def exploration(cfg, seed, plant_cfg=None):
    return episode.run(cfg, seed, "random", plant_cfg=plant_cfg)


def true_weights(net):
    return np.asarray(net.weights)


@pytest.fixture(scope="module")
def noiseless():
    cfg = small_cfg()
    ep = exploration(cfg, 3)
    assert (identify.detect_fires(ep.v_measured)[:-1].sum(0) >= 3).all()  # the premise: every neuron fires
    return cfg, ep


def test_known_neurons_recover_a_small_network_exactly(noiseless):
    cfg, ep = noiseless
    fit = identify.from_episode(ep, params=izh.params_from(cfg))
    r = identify.compare(fit.model, ep.net)
    assert (r["precision"], r["recall"], r["sign_errors"]) == (1.0, 1.0, 0)
    np.testing.assert_allclose(true_weights(fit.model), true_weights(ep.net), atol=1e-6)


def test_estimated_neurons_recover_the_network_and_the_parameters(noiseless):
    cfg, ep = noiseless
    fit = identify.from_episode(ep)
    np.testing.assert_allclose(true_weights(fit.model), true_weights(ep.net), atol=1e-4)
    p, t = fit.model.params, izh.params_from(cfg)
    for k in ("a", "b", "c", "d"):
        np.testing.assert_allclose(getattr(p, k), getattr(t, k), rtol=1e-4, err_msg=k)
    assert np.array_equal(fit.model.inhibitory, ep.net.inhibitory)
    assert (fit.model.i_ex, fit.model.i_in) == pytest.approx((15.0, -3.0), abs=1e-4)


def test_the_noisy_jittered_plant_is_identified(noiseless):
    cfg, _ = noiseless
    pc = small_cfg(NOISY + ["task.t_e=1000", "task.t_s=500"])
    ep = exploration(small_cfg(["task.t_e=1000", "task.t_s=500"]), 3, pc)
    fit = identify.from_episode(ep, holdout=0.2)
    r = identify.compare(fit.model, ep.net, plant.jittered_params(pc, ep.net.n, 3))
    assert r["precision"] == 1.0 and r["recall"] == 1.0, r
    assert r["weight_mae"] < 0.5 and r["a_rel_error"] < 0.1 and r["c_rel_error"] < 0.02, r
    assert fit.quality["holdout_rmse_mv"] < 10 < fit.quality["holdout_rmse_hold_mv"], fit.quality
    # the noise levels the plant drew (current 1.0, v 0.5), told from the residuals
    assert fit.quality["current_noise_std"] == pytest.approx(1.0, rel=0.15), fit.quality
    assert fit.quality["v_noise_std"] == pytest.approx(0.5, rel=0.15), fit.quality


def test_a_noiseless_recording_shows_no_noise(noiseless):
    q = identify.from_episode(noiseless[1]).quality
    assert q["current_noise_std"] < 1e-3 and q["v_noise_std"] < 1e-3, q


def test_identification_uses_only_the_recorded_arrays(noiseless):
    _, ep = noiseless
    # the same arrays with a network the recording does not describe give the same model
    a = identify.identify(ep.v_measured, ep.i_ext, ep.net.ctrl, ep.net.v1, ep.net.v2).model
    b = identify.from_episode(ep).model
    assert json.dumps(a.to_dict(), sort_keys=True) == json.dumps(b.to_dict(), sort_keys=True)


def test_silent_neurons_are_reported_and_their_out_edges_are_not_guessed():
    cfg = config.load("paper-n15", EXPLORE)
    ep = exploration(cfg, 1)  # neurons 5, 7 and 8 are not reached from V_ctrl: they never fire
    fit = identify.from_episode(ep)
    assert set(fit.quality["silent_neurons"]) >= {5, 7, 8}
    r = identify.compare(fit.model, ep.net, fires=fit.fires, min_fires=3)
    assert r["precision"] == 1.0 and r["recall_identifiable"] == 1.0 and r["recall"] < 1.0, r
    assert not np.isin(fit.model.src, [5, 7, 8]).any()
    from spikeloop.tools.identify import render

    text = render({"n": 15, "steps": 410, "model": "m.json", "fit": fit.quality, "stimulated_start": False})
    assert "a recording whose start drives every neuron finds them: --set init.steps=200 --set init.amplitude=20" in text, text
    # a recording that had that start is not told to have it
    text = render({"n": 15, "steps": 410, "model": "m.json", "fit": fit.quality, "stimulated_start": True})
    assert "silent neurons" in text and "--set init.steps" not in text, text


def test_a_stimulated_start_finds_the_edges_out_of_neurons_no_input_reaches():
    # seed 1 again, with the start that drives every neuron: 5, 7 and 8 fire there, and the
    # edges out of them, missed above, are found from those fires alone
    start = list(identify.STIMULATED_START)
    ep = exploration(config.load("paper-n15", EXPLORE + start), 1)
    k0 = config.load("paper-n15", start).init.steps
    assert not identify.detect_fires(ep.v_measured[k0 + 50:])[:, [5, 7, 8]].any()  # silent once the start's activity dies
    fit = identify.from_episode(ep)
    assert fit.quality["silent_neurons"] == []
    r = identify.compare(fit.model, ep.net, fires=fit.fires, min_fires=3)
    assert r["precision"] == 1.0 and r["recall"] == 1.0 and r["weight_max_error"] < 1e-3, r
    assert np.isin(fit.model.src, [5, 7, 8]).any()
    assert identify.stimulated_start(config.load("paper-n15", start).init)
    assert not identify.stimulated_start(config.load("paper-n15").init)


def test_the_model_round_trips_through_model_json(noiseless, tmp_path):
    _, ep = noiseless
    fit = identify.from_episode(ep, holdout=0.2)
    path = tmp_path / "MODEL.json"
    mdl.save(fit.model, path, extra={"fit": fit.quality})
    back = mdl.load(path)
    assert np.array_equal(true_weights(back), true_weights(fit.model))
    for k in ("a", "b", "c", "d"):
        assert np.array_equal(getattr(back.params, k), getattr(fit.model.params, k))
    d = json.loads(path.read_text())
    assert {"n", "ctrl", "v1", "v2", "inhibitory", "edges", "i_ex", "i_in", "weights", "neuron", "synapse"} <= set(d)
    # a model file read as a plain network: the RunInfo network_json fields
    plain = network.Network.from_dict(d)
    assert plain.n_edges == back.n_edges and np.array_equal(plain.ctrl, ep.net.ctrl)


def test_a_controller_plans_with_an_identified_model(noiseless):
    cfg, ep = noiseless
    fit = identify.from_episode(ep)
    # Inputs within the exploration's [0, u_max]: the identified model is the true one to 1e-4 on the
    # states it saw, so the plans, hence the runs, agree.  Below rest (the default u_min) a near tie
    # between two plans can fall the other way, so there both runs must succeed.
    task = small_cfg(["task.t_e=20", "task.t_s=10", "controller.first_search_rounds=8", "controller.u_min=0"])
    with_truth = episode.run(task, 3, "default")
    with_model = episode.run(task, 3, "default", model=fit.model)
    assert with_model.objective == with_truth.objective
    assert np.array_equal(with_model.i_ctrl, with_truth.i_ctrl)
    held = small_cfg(["task.t_e=20", "task.t_s=10", "controller.first_search_rounds=8"])
    assert episode.run(held, 3, "default", model=fit.model).success and episode.run(held, 3, "default").success


def test_a_model_for_another_plant_is_refused(noiseless):
    cfg, ep = noiseless
    fit = identify.from_episode(ep)
    with pytest.raises(ValueError, match="neurons"):
        episode.run(config.load("paper-n15"), 0, "default", model=fit.model)


@pytest.mark.parametrize("cur, vs, want", [
    (1.0, 0.5, "--set controller.noise_std=1"),
    (0.32, 0.49, "measurement noise alone reads as a current std this large"),  # v noise only, measured
    (1e-9, 1e-9, "current std 1e-09, v std 1e-09\n"),
])
def test_identify_suggests_planning_against_process_noise_only_where_it_is_told(cur, vs, want):
    from spikeloop.tools.identify import render

    q = {"edges": 3, "fit_steps": 400, "silent_neurons": [], "current_noise_std": cur, "v_noise_std": vs}
    text = render({"n": 9, "steps": 400, "model": "m.json", "fit": q}) + "\n"
    assert want in text, text
    assert ("controller.noise_std" in text) == (cur == 1.0)


def test_a_short_recording_tells_no_noise():
    cfg = small_cfg(NOISY[:1] + ["task.t_e=100", "task.t_s=50"])
    ep = exploration(small_cfg(["task.t_e=100", "task.t_s=50"]), 3, cfg)
    fit = identify.from_episode(ep)
    assert "current_noise_std" not in fit.quality and fit.quality["fit_steps"] < identify.NOISE_MIN_STEPS
    from spikeloop.tools.identify import render

    text = render({"n": 9, "steps": 110, "model": "m.json", "fit": fit.quality})
    assert f"noise: not told from {fit.quality['fit_steps']} fitted steps" in text, text


@pytest.mark.parametrize("change, what", [
    (lambda d: d["synapse"].update(sigma=float("nan")), "synapse.sigma"),
    (lambda d: d["synapse"].update(sigma=0.0), "synapse.sigma"),
    (lambda d: d["neuron"].update(v_peak=float("nan")), "neuron.v_peak"),
    (lambda d: d["neuron"].update(dt=0.0), "neuron.dt"),
    (lambda d: d["edges"][0].__setitem__(0, 0.5), "edges must name neurons by integer index"),
    (lambda d: d["ctrl"].__setitem__(0, 1.5), "ctrl must name neurons"),
    (lambda d: d.update(i_ex=float("nan")), "i_ex and i_in must be finite"),
    (lambda d: d.update(neuron=[1, 2]), "neuron must be an object of a, b, c, d"),
    (lambda d: d["neuron"].pop("b"), "neuron.b is missing"),
    (lambda d: d["synapse"].update(sigma=[1, 2]), "synapse.sigma must be a number"),
])
def test_a_model_file_with_values_no_plant_could_have_is_refused(tmp_path, change, what):
    cfg = config.load("paper-n15")
    d = mdl.from_network(network.generate(cfg, 0), cfg).to_dict()
    path = tmp_path / "m.json"
    path.write_text(json.dumps(d))
    assert mdl.load(path).n == 15  # the model as written loads
    change(d)
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=what):
        mdl.load(path)
