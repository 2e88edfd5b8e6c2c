"""The paper's equations written out again by hand, for the science core's unit tests.

Expected values are worked out by hand (or from the equations written out
again here), never by calling the code under test.  References are to
Aizawa et al., "Manipulation of Neuronal Network Firing Patterns using
Temporal Deep Unfolding-based MPC":

* (discrete:1)-(discrete:2): the discrete Izhikevich map, reset v <- v - (30 - c),
  u <- u + d whenever v[k] >= 30;
* (I_ij[k]), (def:Svj): the soft synapse S(v) = 1 / (1 + exp(-sigma (v - 20)));
* (cost_first), (cost_last): the MPC stage costs;
* (obj) and Table I: fire counts on [0, T_s) and [T_s, T_e].
"""

from __future__ import annotations

import math

from spikeloop import config, izhikevich as izh

FS = izh.IzhikevichParams(a=0.1, b=0.2, c=-65.0, d=2.0, v_peak=30.0, dt=1.0)


def hand_step(v, u, i, a=0.1, b=0.2, c=-65.0, d=2.0, dt=1.0):
    """Scalar (discrete:1)-(discrete:2), written out again."""
    if v < 30.0:
        return v + (0.04 * v * v + 5.0 * v + 140.0 - u + i) * dt, u + a * (b * v - u) * dt
    return v - (30.0 - c), u + d


def hand_s(v, sigma=0.38):
    return 1.0 / (1.0 + math.exp(-sigma * (v - 20.0)))


def cfg_sizes(sizes=(5, 5, 5), **net):
    return config.from_dict({"network": {"module_sizes": list(sizes), **net}})
