"""`spikeloop evaluate`: JSON report, agreement with episode.run, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spikeloop.tools import cli
from spikeloop.tools import evaluate
from spikeloop import config, episode

SETS = ["controller.candidates=24", "controller.search_rounds=2", "controller.refine_iterations=0"]


def run_json(capsys, argv):
    assert cli.main(["evaluate", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_report_matches_episode_runs(capsys):
    argv = ["paper-n15", "--seeds", "0:2", "--json", "--no-progress"]
    for s in SETS:
        argv += ["--set", s]
    res = run_json(capsys, argv)
    for key in ("success_rate", "median_objective", "median_solve_ms", "p99_solve_ms", "baseline", "per_seed"):
        assert key in res
    assert [r["seed"] for r in res["per_seed"]] == [0, 1]
    cfg = config.load("paper-n15", SETS)
    objectives = []
    for row in res["per_seed"]:
        ep = episode.run(cfg, row["seed"], "default")
        assert row["fires"] == ep.fires.as_dict()
        assert row["objective"] == ep.objective
        assert row["success"] == ep.success
        objectives.append(ep.objective)
    assert res["median_objective"] == pytest.approx(float(np.median(objectives)))
    base = res["baseline"]
    for key in ("success_rate", "median_objective", "median_solve_ms", "p99_solve_ms"):
        assert key in base
    for row in base["per_seed"]:
        assert row["fires"] == episode.run(cfg, row["seed"], "none").fires.as_dict()
    assert res["paper"]["objective"] == 18


def test_custom_config_shows_no_paper_numbers(capsys, tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text("[network]\nmodule_sizes = [3, 3, 3]\n")
    res = run_json(capsys, [str(path), "--seeds", "0:1", "--json", "--no-progress",
                            "--controller", "none"])
    assert "paper" not in res
    assert res["controller"] == "none"


def test_summary_pools_solve_times_over_seeds():
    rows = [
        {"objective": 3, "success": True, "reachable": True, "fires": {"v1_i1": 1, "v2_i1": 0, "v1_i2": 0, "v2_i2": 2}},
        {"objective": 5, "success": False, "reachable": True, "fires": {"v1_i1": 0, "v2_i1": 0, "v1_i2": 1, "v2_i2": 6}},
        {"objective": 9, "success": False, "reachable": False, "fires": {"v1_i1": 4, "v2_i1": 0, "v1_i2": 0, "v2_i2": 5}},
    ]
    s = evaluate.summarize(rows, [np.array([1.0, 2.0, 3.0]), np.array([100.0])])
    assert s["success_rate"] == pytest.approx(1 / 3)
    assert s["reachable_seeds"] == 2 and s["success_rate_reachable"] == 0.5
    assert s["median_objective"] == 5.0
    assert s["median_margins"] == {"i1": 1.0, "i2": 5.0}
    assert s["median_solve_ms"] == 2.5  # median of the 4 pooled steps, not of per-seed medians
    assert s["p99_solve_ms"] == pytest.approx(np.percentile([1, 2, 3, 100], 99))


def test_table_output(capsys):
    assert cli.main(["evaluate", "paper-n30", "--seeds", "0:1", "--controller", "none", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "paper (Table I)" in out and "none (baseline)" in out and "seed      0" in out
    assert "of reachable" in out and "margins" in out


def test_json_marks_reachability_and_margins(capsys):
    # paper-n15 seed 7: no excitatory edge from V_ctrl into V2 (README, Results)
    assert cli.main(["evaluate", "paper-n15", "--seeds", "6:8", "--controller", "none", "--no-progress", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    by_seed = {r["seed"]: r for r in res["per_seed"]}
    assert by_seed[6]["reachable"] and not by_seed[7]["reachable"]
    assert by_seed[7]["reach"] == {"v1": "direct", "v2": "indirect"}
    assert res["reachable_seeds"] == 1
    f = by_seed[6]["fires"]
    assert by_seed[6]["margins"] == {"i1": f["v1_i1"] - f["v2_i1"], "i2": f["v2_i2"] - f["v1_i2"]}
    assert res["paper"]["margins"] == {"i1": 6, "i2": 12}


@pytest.mark.parametrize(
    "argv",
    [
        ["no-such-preset", "--seeds", "0:2"],
        ["paper-n15", "--seeds", "5:2"],
        ["paper-n15", "--seeds", "a:b"],
        ["paper-n15", "--seeds", "0:1", "--controller", "no-such-controller"],
        ["paper-n15", "--seeds", "0:1", "--set", "controller.nope=1"],
        ["paper-n15", "--seeds", "0:1", "--identify", "20.5"],
    ],
)
def test_bad_arguments_exit_2(argv, capsys):
    assert cli.main(["evaluate", *argv]) == 2
    assert "spikeloop evaluate" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["evaluate", "run"])
@pytest.mark.parametrize("field, section", [("controller.u_max=20", "controller"), ("controller.horizon=5", "controller"),
                                            ("task.t_e=40", "task")])
def test_plant_set_refuses_what_is_not_the_plants_alone(command, field, section, capsys, tmp_path):
    """`run` gives the controller the plant's config and `evaluate` does not: such a field would differ between them."""
    out = tmp_path / "never.mcap"
    argv = [command, "paper-n15", "--plant-set", field] + (["--seeds", "0:1"] if command == "evaluate" else ["--out", str(out)])
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert f"--plant-set {field.split('=')[0]}: [{section}]" in err and "give it with --set" in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_plant_set_and_identify(capsys):
    argv = ["evaluate", "paper-n15", "--seeds", "0:1", "--controller", "none", "--no-progress", "--json",
            "--plant-set", "neuron.jitter=0.1", "--identify", "300"]
    assert cli.main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["plant_differs"] == {"neuron.jitter": [0.0, 0.1]}
    ident = res["identification"]
    assert ident["explore_ms"] == 300 and len(ident["per_seed"]) == 1 and 0.9 <= ident["precision_mean"] <= 1.0
    assert cli.main(["evaluate", "paper-n15", "--seeds", "0:1", "--identify", "5"]) == 2
    assert "--identify 5" in capsys.readouterr().err


def test_identify_after_a_stimulated_start_finds_the_edges_no_input_reaches(capsys, monkeypatch):
    runs = []
    real_run = evaluate.episode.run

    def run(cfg, seed, controller=None, **kw):
        runs.append((controller, cfg))
        return real_run(cfg, seed, controller, **kw)

    monkeypatch.setattr(evaluate.episode, "run", run)
    # seed 1: neurons 5, 7 and 8 never fire under control, so 300 ms of it misses their out-edges
    argv = ["evaluate", "paper-n15", "--seeds", "1:2", "--controller", "none", "--no-progress", "--json", "--identify", "300"]
    assert cli.main(argv) == 0
    plain = json.loads(capsys.readouterr().out)["identification"]
    assert not plain["stimulated_start"] and plain["recall_mean"] < 0.8 and plain["recall_identifiable_mean"] == 1.0
    assert cli.main([*argv, "--stimulated-start"]) == 0
    ident = json.loads(capsys.readouterr().out)["identification"]
    assert ident["stimulated_start"] and ident["precision_mean"] == 1.0 and ident["recall_mean"] == 1.0, ident
    explorations = [c for name, c in runs if name == "random"]
    assert [(c.init.steps, c.n_steps) for c in explorations] == [(10, 300), (200, 100)]  # 300 ms in all with the start
    assert all(c.init.steps == 10 for name, c in runs if name != "random")  # the episodes scored keep the plant's start
    with pytest.raises(ValueError, match="leave 0 control steps"):
        evaluate.identified(config.load("paper-n15"), 1, 200, stimulate=True)
    assert cli.main(["evaluate", "paper-n15", "--seeds", "1:2", "--identify", "210", "--stimulated-start"]) == 2
    assert "give at least 220 ms (its start takes 200)" in capsys.readouterr().err
    assert cli.main(["evaluate", "paper-n15", "--seeds", "1:2", "--stimulated-start"]) == 2
    assert "give --identify" in capsys.readouterr().err


def test_the_report_says_whether_the_controller_plans_against_the_plants_process_noise(capsys):
    small = ["--no-progress", "--seeds", "1:2", "--plant-set", "noise.current_std=0.5"] + sum(
        (["--set", s] for s in SETS + ["controller.pulse_keep=0", "controller.first_search_rounds=2",
                                       "controller.noise_paths=2"]), [])
    assert cli.main(["evaluate", "paper-n15", *small]) == 0
    assert "the controller plans as if there were none (--set controller.noise_std=0.5 plans against it)" in (
        capsys.readouterr().out)
    res = run_json(capsys, ["paper-n15", *small, "--set", "controller.noise_std=0.5", "--json"])
    assert res["process_noise"] == {"plant_std": 0.5, "planned_std": 0.5}
    assert cli.main(["evaluate", "paper-n15", *small, "--set", "controller.noise_std=0.5"]) == 0
    assert "the controller plans against std 0.5" in capsys.readouterr().out
    # a controller that plans nothing is told nothing
    blind = run_json(capsys, ["paper-n15", *small, "--controller", "none", "--json"])
    assert "process_noise" not in blind and blind["plant_differs"] == {"noise.current_std": [0.0, 0.5]}


def test_no_reachable_seed_is_no_success_rate_not_zero(capsys):
    assert cli.main(["evaluate", "paper-n15", "--seeds", "7:8", "--controller", "none", "--no-progress", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["reachable_seeds"] == 0 and res["success_rate_reachable"] is None
    assert cli.main(["evaluate", "paper-n15", "--seeds", "7:8", "--controller", "none", "--no-progress"]) == 0
    assert "n/a (none)" in capsys.readouterr().out
