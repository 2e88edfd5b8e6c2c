"""benchmarks/paper_diagnosis.py: the structure of the paper cost's gradient at the first control step."""

from __future__ import annotations

import numpy as np

from spikeloop.benchmarks import paper_diagnosis


def test_input_reaches_the_cost_two_steps_later():
    _, ctl, v, u = paper_diagnosis.first_step("paper-n15", 0)
    res = paper_diagnosis.gradient_structure(ctl, v, u)
    g = res["norm"]
    hz = g.shape[0]
    assert hz == ctl.cfg.controller.horizon == 10
    # x[j] moves V_ctrl at step j + 1 and V1 / V2 only at j + 2: stage 1 and every stage's last entry see nothing
    assert g[0, 0] == 0.0
    assert all(g[h - 1, h - 1] == 0.0 for h in range(1, hz + 1))
    assert np.isnan(g[np.triu_indices(hz, 1)]).all()
    # ... while earlier entries of the later stages do get a gradient
    assert any(g[h - 1, j] > 0.0 for h in range(3, hz + 1) for j in range(h - 1))
    assert g[-1, 0] > 0.0 and res["max_abs"] > 1.0
