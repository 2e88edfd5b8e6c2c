"""task.objective: what plan-scoring controllers maximise."""

from __future__ import annotations

import numpy as np
import pytest

from spikeloop import config
from spikeloop.config import ConfigError
from spikeloop.network import generate
from spikeloop.objective import Fires, plan_score
from spikeloop import mpc

# V1, V2 in I1; V1, V2 in I2
COUNTS = np.array([
    [8, 2, 4, 16],   # the paper's N = 15 result: margins 6 and 12
    [1, 0, 0, 30],   # margins 1 and 30: the larger sum, a weak first phase
    [0, 0, 0, 0],    # silent: fails the criterion in both phases
    [3, 2, 0, 5],    # I1 fails the 2x criterion by 1
])


def test_sum_is_the_papers_objective_minus_the_shortfall():
    cfg = config.load("paper-n15")
    s = plan_score(COUNTS, cfg, violation_weight=30.0)
    objective = [Fires(*map(int, c)).objective for c in COUNTS]
    assert s.tolist() == [objective[0], objective[1], objective[2] - 30 * 2, objective[3] - 30 * 1]
    assert s[1] > s[0]


def test_balanced_weighs_the_first_phase():
    cfg = config.load("paper-n15", ["task.objective=balanced", "task.i1_weight=10"])
    s = plan_score(COUNTS, cfg, violation_weight=30.0)
    assert s[0] == 10 * 6 + 12 and s[1] == 10 * 1 + 30
    assert s[0] > s[1]  # the ranking of the two successes flips


def test_the_default_controller_scores_with_it():
    cfg = config.load("paper-n15", ["task.objective=balanced", "task.i1_weight=10"])
    ctl = mpc.DefaultMPC(cfg, generate(cfg, 1), 1)
    ctl.reset()
    # no fire seen yet; one plan that makes V1 fire at step 1 (I1) and V2 at step 15 (I2)
    fires = np.zeros((1, 20, 2))
    fires[0, 0, 0] = 1
    fires[0, 14, 1] = 2
    assert ctl.score(0, fires)[0] == plan_score(np.array([[1, 0, 0, 2]]), cfg, cfg.controller.violation_weight)[0]


@pytest.mark.parametrize("field", ["task.objective=mean", "task.i1_weight=0", "task.i1_weight=nan", "task.i1_weight=-1"])
def test_bad_values_are_refused_naming_the_field(field):
    with pytest.raises(ConfigError, match=field.split("=")[0].replace(".", r"\.")):
        config.load("paper-n15", [field])


def test_margins_text_names_both_phases_beside_the_papers():
    from spikeloop.objective import margins_text

    f = {"v1_i1": 3, "v2_i1": 1, "v1_i2": 2, "v2_i2": 20}
    assert margins_text(f, "paper-n30") == "margins: I1 (V1 - V2) 2, I2 (V2 - V1) 18  (the paper's: 6, 21)"
    assert margins_text(f, "my-net") == "margins: I1 (V1 - V2) 2, I2 (V2 - V1) 18"
