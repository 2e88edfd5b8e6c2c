"""The structural reachability test evaluate reports, on hand-made networks."""

from __future__ import annotations

import numpy as np

from spikeloop.network import Network, reachability, reachable


def net(edges, inhibitory=(), i_ex=15.0, i_in=-3.0) -> Network:
    # V_ctrl = {0, 1}, V1 = {2, 3}, V2 = {4, 5}
    return Network.from_dict({
        "n": 6, "ctrl": [0, 1], "v1": [2, 3], "v2": [4, 5], "inhibitory": list(inhibitory),
        "edges": [list(e) for e in edges], "i_ex": i_ex, "i_in": i_in,
    })


def test_direct_excitatory_edges_into_both_targets():
    n = net([(0, 2), (1, 5)])
    assert reachability(n) == {"v1": "direct", "v2": "direct"}
    assert reachable(n)


def test_target_reached_only_through_the_other_module_is_indirect():
    n = net([(0, 2), (2, 4)])
    assert reachability(n) == {"v1": "direct", "v2": "indirect"}
    assert not reachable(n)


def test_inhibitory_edge_from_ctrl_does_not_reach():
    n = net([(0, 2), (1, 4)], inhibitory=[1])
    assert reachability(n) == {"v1": "direct", "v2": "none"}
    # an inhibitory V1 neuron does not relay excitation either
    n = net([(0, 2), (2, 4)], inhibitory=[2])
    assert reachability(n)["v2"] == "none"


def test_edges_into_ctrl_or_out_of_targets_only_do_not_count():
    n = net([(2, 0), (4, 1), (2, 3)])
    assert reachability(n) == {"v1": "none", "v2": "none"}


def test_multi_hop_through_ctrl_and_back():
    # 0 -> 1 (within V_ctrl) -> 3 is still direct from V_ctrl's neuron 1
    n = net([(0, 1), (1, 3), (3, 2), (2, 5)])
    assert reachability(n) == {"v1": "direct", "v2": "indirect"}


def test_negative_i_ex_means_no_excitation():
    n = net([(0, 2), (1, 5)], i_ex=-1.0)
    assert reachability(n) == {"v1": "none", "v2": "none"}
    assert not np.any(n.presyn_weight > 0)
