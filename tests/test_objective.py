"""Fire counts, success, stage costs (spikeloop/objective.py): eqs. (obj), (cost_first), (cost_last), Table I."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spikeloop import config, objective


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
        # the batched form that controllers and the per-period counter use
        assert objective.meets_criterion(np.array([counts, (0, 0, 0, 0)])).tolist() == [ok, False]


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
