"""Every config field is checked at load time, with a one-line error naming the field."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spikeloop import config
from spikeloop.config import ConfigError

BASE = config.load("paper-n15").to_dict()
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def with_field(sec: str, key: str, value) -> dict:
    data = {s: dict(v) if isinstance(v, dict) else v for s, v in BASE.items()}
    data[sec] = {**data.get(sec, {}), key: value}
    return data


def rejects(data: dict, field: str) -> str:
    with pytest.raises(ConfigError) as exc:
        config.from_dict(data)
    msg = str(exc.value)
    assert field in msg and "\n" not in msg, msg
    return msg


def fields_of(kind: str) -> list[tuple[str, str]]:
    out = []
    for sec, cls in config._SECTIONS.items():
        for f in dataclasses.fields(cls):
            if kind in str(f.type) and "tuple" not in str(f.type):
                out.append((sec, f.name))
    return out


FLOAT_FIELDS = fields_of("float")
INT_FIELDS = fields_of("int")
# Integer fields that count something: below their minimum they mean nothing.
MINIMUM = {
    ("synapse", "tau"): 1, ("init", "steps"): 0, ("controller", "horizon"): 1, ("controller", "iterations"): 0,
    ("controller", "refine_iterations"): 0, ("controller", "candidates"): 1, ("controller", "search_rounds"): 0,
    ("controller", "first_search_rounds"): 0, ("controller", "rescue_rounds"): 0, ("controller", "rescue_restarts"): 0, ("controller", "restart_rounds"): 1, ("controller", "head_rounds"): 0, ("controller", "steady_rounds"): 0, ("controller", "seed_offset"): 0,
    ("noise", "seed_offset"): 0,
}


# -- the values that gave silent nonsense ----------------------------------------


@pytest.mark.parametrize(
    "override, field",
    [
        ("network.i_ex=nan", "network.i_ex"),
        ("controller.device=tpu", "controller.device"),
        ("controller.device=cuda:x", "controller.device"),
        ("network.i_ex=inf", "network.i_ex"),
        ("network.i_in=-inf", "network.i_in"),
        ("synapse.sigma=nan", "synapse.sigma"),
        ("synapse.sigma=inf", "synapse.sigma"),
        ("synapse.sigma=-0.38", "synapse.sigma"),
        ("network.ctrl=[0, 1, 2, 3, 4.5]", "network.ctrl"),
        ("network.v1=[5, 6, 7, 8, true]", "network.v1"),
        ("task.t_s=0.5", "task.t_s"),
        ("task.t_e=0.5", "task.t_e"),
        ("task.t_e=20.5", "task.t_e"),
        ("task.t_s=9.5", "task.t_s"),
        ("task.t_e=1e12", "task.t_e = 1e+12 ms"),
        ("task.t_e=1e300", "task.t_e = 1e+300 ms"),
        ("init.steps=20000000", "init.steps = 20000000"),
        ("init.steps=-3", "init.steps"),
        ("init.amplitude=-1", "init.amplitude"),
        ("init.amplitude=nan", "init.amplitude"),
        ("neuron.dt=nan", "neuron.dt"),
        ("neuron.dt=inf", "neuron.dt"),
        ("clock.speed=inf", "clock.speed"),
        ("clock.step_timeout_s=inf", "clock.step_timeout_s"),
        ("controller.horizon=2.5", "controller.horizon"),
        ("controller.horizon=true", "controller.horizon"),
        ("controller.incremental=2", "controller.incremental"),
        ("controller.name=7", "controller.name"),
        ("controller.dtype=float16", "controller.dtype"),
        ("faults.controller_timeout_s=inf", "faults.controller_timeout_s"),
        ("noise.current_std=-1", "noise.current_std"),
        ("noise.v_std=nan", "noise.v_std"),
        ("noise.seed_offset=1.5", "noise.seed_offset"),
        ("neuron.jitter=1", "neuron.jitter"),
        ("neuron.jitter=-0.1", "neuron.jitter"),
        ("plant.private=2", "plant.private"),
    ],
)
def test_reported_values_are_refused_naming_the_field(override, field):
    with pytest.raises(ConfigError) as exc:
        config.load("paper-n15", [override])
    assert field in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_a_run_up_to_the_longest_loads():
    longest = config.MAX_STEPS - config.load("paper-n15").init.steps
    assert config.load("paper-n15", [f"task.t_e={longest}"]).n_steps == longest
    with pytest.raises(ConfigError, match=f"at most {config.MAX_STEPS:,}"):
        config.load("paper-n15", [f"task.t_e={longest + 1}"])


def test_whole_step_times_still_load():
    cfg = config.load("paper-n15", ["neuron.dt=0.5", "task.t_s=9.5", "task.t_e=19"])
    assert (cfg.switch_step, cfg.n_steps) == (19, 38)
    assert config.load("paper-n15", ["init.steps=0", "init.amplitude=0"]).init.steps == 0


# -- properties over every field --------------------------------------------------


@SETTINGS
@given(field=st.sampled_from(FLOAT_FIELDS), value=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_no_float_field_takes_a_non_finite_value(field, value):
    rejects(with_field(*field, value), ".".join(field))


@SETTINGS
@given(field=st.sampled_from(sorted(MINIMUM)), below=st.integers(min_value=1, max_value=10**6))
def test_counts_below_their_minimum_are_refused(field, below):
    rejects(with_field(*field, MINIMUM[field] - below), ".".join(field))


@SETTINGS
@given(field=st.sampled_from(INT_FIELDS), value=st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: not x.is_integer()))
def test_integer_fields_refuse_fractions(field, value):
    rejects(with_field(*field, value), ".".join(field))


@SETTINGS
@given(
    module=st.sampled_from(["ctrl", "v1", "v2", "inhibitory"]),
    pos=st.integers(0, 2),
    value=st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: not x.is_integer()),
)
def test_index_lists_refuse_fractions(module, pos, value):
    idx = list(BASE["network"][module])
    idx[pos] = value
    rejects(with_field("network", module, idx), f"network.{module}")


@SETTINGS
@given(
    field=st.sampled_from(["p_in", "p_out", "inhibitory_fraction", "out_fraction"]),
    value=st.one_of(st.floats(max_value=-1e-12), st.floats(min_value=1 + 1e-9), st.just(math.nan)),
)
def test_fractions_outside_unit_interval_are_refused(field, value):
    rejects(with_field("network", field, value), f"network.{field}")


@SETTINGS
@given(
    dt=st.sampled_from([0.05, 0.1, 0.25, 0.5, 1.0, 2.0]),
    s_steps=st.integers(1, 200),
    extra=st.integers(1, 200),
    offset=st.sampled_from([0.0, 0.3, 0.5, 0.7]),
)
def test_times_must_be_whole_steps(dt, s_steps, extra, offset):
    data = with_field("neuron", "dt", dt)
    data["task"] = {"t_s": s_steps * dt, "t_e": (s_steps + extra + offset) * dt}
    if offset:
        rejects(data, "task.t_e")
    else:
        cfg = config.from_dict(data)
        assert (cfg.switch_step, cfg.n_steps) == (s_steps, s_steps + extra)


@SETTINGS
@given(t=st.floats(min_value=0.0, max_value=1.0, exclude_max=True), dt=st.sampled_from([0.5, 1.0, 2.0]))
def test_a_switch_below_one_step_is_refused(t, dt):
    data = with_field("neuron", "dt", dt)
    data["task"] = {"t_s": t * dt, "t_e": 20 * dt}
    rejects(data, "task.t_s")


@SETTINGS
@given(
    i_ex=st.floats(-100, 100), i_in=st.floats(-100, 100), sigma=st.floats(1e-3, 10),
    steps=st.integers(0, 50), amplitude=st.floats(0, 100), tau=st.integers(1, 5),
    speed=st.floats(0.01, 100), horizon=st.integers(1, 30),
)
def test_valid_values_load_and_survive_the_json_round_trip(i_ex, i_in, sigma, steps, amplitude, tau, speed, horizon):
    data = with_field("network", "i_ex", i_ex)
    data["network"]["i_in"] = i_in
    data["synapse"] = {**data["synapse"], "sigma": sigma, "tau": tau}
    data["init"] = {**data["init"], "steps": steps, "amplitude": amplitude}
    data["clock"] = {**data["clock"], "speed": speed}
    data["controller"] = {**data["controller"], "horizon": horizon}
    cfg = config.from_dict(data)
    assert (cfg.network.i_ex, cfg.synapse.sigma, cfg.init.steps, cfg.controller.horizon) == (i_ex, sigma, steps, horizon)
    assert config.from_json(cfg.to_json()) == cfg


@SETTINGS
@given(
    current_std=st.floats(0, 100), v_std=st.floats(0, 100), jitter=st.floats(0, 1, exclude_max=True),
    private=st.booleans(), offset=st.integers(0, 2**32),
)
def test_noise_jitter_and_private_load_and_survive_the_json_round_trip(current_std, v_std, jitter, private, offset):
    data = with_field("noise", "current_std", current_std)
    data["noise"].update(v_std=v_std, seed_offset=offset)
    data["neuron"] = {**data["neuron"], "jitter": jitter}
    data["plant"] = {"private": private}
    cfg = config.from_dict(data)
    assert (cfg.noise.current_std, cfg.noise.v_std, cfg.neuron.jitter, cfg.plant.private) == (current_std, v_std, jitter, private)
    assert config.from_json(cfg.to_json()) == cfg


@SETTINGS
@given(value=st.one_of(st.floats(max_value=-1e-12), st.floats(min_value=1.0), st.just(math.nan)))
def test_jitter_outside_its_range_is_refused(value):
    rejects(with_field("neuron", "jitter", value), "neuron.jitter")


def test_noise_and_private_default_off():
    cfg = config.load("paper-n15")
    assert (cfg.noise.current_std, cfg.noise.v_std, cfg.neuron.jitter, cfg.plant.private) == (0.0, 0.0, 0.0, False)
    # a config written before [noise] and [plant] existed still loads, with them off
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("noise", "plant")}
    old["neuron"] = {k: v for k, v in old["neuron"].items() if k != "jitter"}
    assert config.from_dict(old) == cfg


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:1"])
def test_torch_device_names_load(device):
    assert config.load("paper-n15", [f"controller.device={device}"]).controller.device == device


@pytest.mark.parametrize("override, named", [
    ("network.v1=[0,5,6,7,8,9]", "0 is in both network.ctrl and network.v1"),
    ("network.ctrl=[0,1,20]", "[13, 14, 20] outside it; [2, 3, 4] in none"),
    ("network.v1=[5,5,6,7,8]", "network.v1 repeats [5]"),
    ("network.inhibitory=[6,6]", "network.inhibitory repeats an index"),
])
def test_a_bad_module_layout_names_the_index_that_is_wrong(override, named):
    with pytest.raises(ConfigError, match=None) as e:
        config.load("paper-n15", [override])
    assert named in str(e.value)


@pytest.mark.parametrize("text", ["network..p_in=0.5", ".network.p_in=0.5", "network.p_in.=0.5"])
def test_an_override_with_an_empty_key_chunk_is_refused(text):
    with pytest.raises(ConfigError, match="section.field"):
        config.load("paper-n15", [text])
    assert config.load("paper-n15", [" network.p_in = 0.4"]).network.p_in == 0.4  # spaces around it are fine
