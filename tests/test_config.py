"""Experiment configuration (spikeloop/config.py): presets, overrides, errors, JSON round trips."""

from __future__ import annotations

import json

import pytest

from spikeloop import config, izhikevich as izh
from spikeloop.config import ConfigError

from .by_hand import cfg_sizes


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
            ("controller.u_min=-26", "rest point is unstable"),
            ("controller.u_max=0", "u_max"),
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


def test_overrides_on_a_loaded_config_are_coerced_and_validated_as_by_load():
    cfg = config.load("paper-n30", ["noise.current_std=1.0"])
    out = config.with_overrides(cfg, ["init.amplitude=20", "init.steps=200"])
    assert out.to_json() == config.load("paper-n30", ["noise.current_std=1.0", "init.amplitude=20", "init.steps=200"]).to_json()
    assert isinstance(out.init.amplitude, float) and out.name == "paper-n30" and cfg.init.steps == 10
    with pytest.raises(config.ConfigError):
        config.with_overrides(cfg, ["init.steps=-1"])


def test_module_sizes_and_inhibitory_fraction_overrides_are_not_silently_beaten_by_the_presets_lists():
    from spikeloop.network import generate

    big = config.load("paper-n15", ["network.module_sizes=[10,10,10]"])
    net = generate(big, 0)
    assert net.n == 30 and list(net.v2) == list(range(20, 30))
    assert big.network.inhibitory is None  # the preset's indices belonged to its own layout
    dense = config.load("paper-n15", ["network.inhibitory_fraction=0.6"])
    assert int(generate(dense, 0).inhibitory.sum()) == 9 and dense.network.ctrl == (0, 1, 2, 3, 4)
    # lists given beside them still win, as in a TOML file
    both = config.load("paper-n15", ["network.module_sizes=[4,4,4]", "network.inhibitory=[1]"])
    assert both.network.inhibitory == (1,) and generate(both, 0).n == 12
    assert config.load("paper-n15").network.inhibitory == (6, 9, 13)


def test_a_nodes_set_is_checked_against_the_plant_as_load_would_resolve_it():
    """--set network.module_sizes=[5,5,5] equals paper-n15's sizes, yet drops its inhibitory list: not the plant's run."""
    import argparse

    from spikeloop.messages import RunInfo
    from spikeloop.network import generate
    from spikeloop.nodes.runinfo import check_runinfo

    cfg = config.load("paper-n15")
    net = generate(cfg, 0)
    info = RunInfo(cfg.to_json(), json.dumps(net.to_dict()), net.fingerprint(), 0, "test")
    args = lambda *sets: argparse.Namespace(overrides=list(sets), t_end=None, config=None, seed=None)  # noqa: E731
    assert check_runinfo(args("network.p_in=0.5"), info) is None  # what the plant runs
    why = check_runinfo(args("network.module_sizes=[5,5,5]"), info)
    assert why is not None and "more of the run than network.module_sizes" in why
    assert "the plant runs network.p_in = 0.5" in check_runinfo(args("network.p_in=0.4"), info)


# Measured time of one generation of the first solve's evolutionary search where it finds no plan
# (`spikeloop run scale-10k --t-end 12 --set task.t_s=6`; the slowest machine seen at N = 10,000).
EVOLVE_MS = {"scale-1k": 11, "scale-10k": 57}


@pytest.mark.parametrize("preset", sorted(EVOLVE_MS))
def test_a_scale_presets_first_solve_keeps_a_run_to_seconds_where_its_plan_fails(preset):
    c = config.load(preset).controller
    # the searches going on, restarting and searching I1 alone take minutes at this size
    assert (c.rescue_rounds, c.rescue_restarts, c.head_rounds, c.pulse_keep) == (0, 0, 0, 0)
    # the evolutionary search is kept (it finds the successful plans there), in a few seconds
    assert 0 < c.evolve_rounds * EVOLVE_MS[preset] <= 6000, c.evolve_rounds
