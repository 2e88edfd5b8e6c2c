"""The controller registry (spikeloop/controllers.py): built-ins by name, users' own controllers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from spikeloop import controllers, network


class Twice(controllers.NoControl):
    """A user's controller: twice the step index into every V_ctrl neuron."""

    name = "twice"

    def act(self, k, v, u):
        return np.full(self.nc, 2.0 * k)


@pytest.fixture
def registry():
    saved = dict(controllers.REGISTRY)
    yield controllers.REGISTRY
    controllers.REGISTRY.clear()
    controllers.REGISTRY.update(saved)


@pytest.mark.slow  # starts a process
def test_builtins_are_named_without_importing_them():
    code = (
        "import sys; from spikeloop import controllers;"
        "print(controllers.names()); print(sorted(m for m in ('spikeloop.mpc', 'spikeloop.anytime', 'spikeloop.tdu', 'torch') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == ["['anytime', 'constant', 'default', 'none', 'paper', 'random', 'search', 'tdu']", "[]"]


def test_make_resolves_a_builtin_by_its_place(n15):
    from spikeloop.anytime import AnytimeController
    from spikeloop.mpc import DefaultMPC, PaperTDUMPC

    net = network.generate(n15, 0)
    for name, cls in (("default", DefaultMPC), ("paper", PaperTDUMPC), ("anytime", AnytimeController)):
        assert type(controllers.make(n15, net, 0, name)) is cls
    assert type(controllers.make(n15, net, 0)) is DefaultMPC  # controller.name of the preset


def test_register_a_factory_or_its_place(registry, n15):
    net = network.generate(n15, 0)
    controllers.register("twice", Twice)
    controllers.register("twice-by-place", f"{__name__}:Twice")
    assert {"twice", "twice-by-place"} <= set(controllers.names())
    for name in ("twice", "twice-by-place"):
        ctl = controllers.make(n15, net, 0, name)
        assert isinstance(ctl, Twice) and ctl.act(3, None, None).tolist() == [6.0] * 5
    with pytest.raises(ValueError, match="module:attr"):
        controllers.register("bad", "no_colon_here")


def test_unknown_name(n15):
    with pytest.raises(KeyError, match="unknown controller 'bogus'; known: anytime, constant, default"):
        controllers.make(n15, network.generate(n15, 0), 0, "bogus")
