"""Zenoh key expressions of spikeloop, all below one configurable prefix.

Several independent runs can share a zenoh network by giving each its own
prefix (e.g. ``lab/run7``).
"""

from __future__ import annotations

DEFAULT_PREFIX = "spikeloop"

# Characters with a meaning in zenoh key expressions (wildcards, DSL, query
# separator, fragment); a literal key must not contain them.
_RESERVED = frozenset("*$?#")


def _check_chunks(text: str, what: str) -> None:
    if not text:
        raise ValueError(f"{what} must not be empty")
    bad = sorted(_RESERVED.intersection(text))
    if bad:
        raise ValueError(f"{what} {text!r} contains reserved character(s) {' '.join(bad)}")
    if text.startswith("/") or text.endswith("/"):
        raise ValueError(f"{what} {text!r} must not start or end with '/'")
    if "//" in text:
        raise ValueError(f"{what} {text!r} contains an empty chunk ('//')")


class Keys:
    """The key expressions of one spikeloop run.

    potentials   plant -> controller: Potentials, every step
    currents     controller -> plant: Currents requested for a step
    plans        controller -> plant: Plan, for the plant's executor (clock.executor = "plant")
    applied      plant: Currents actually applied at a step
    diagnostics  plant: Diagnostics counters (diagnostics_of(node) for any node's)
    events       any node: Event (the node name is inside the message)
    runinfo      plant: RunInfo, published once at start and served by a queryable
    alive(node)  liveliness token of a node
    """

    __slots__ = (
        "prefix",
        "potentials",
        "currents",
        "plans",
        "applied",
        "diagnostics",
        "events",
        "runinfo",
        "all",
        "alive_all",
    )

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        if not isinstance(prefix, str):
            raise TypeError(f"prefix must be str, got {type(prefix).__name__}")
        _check_chunks(prefix, "key prefix")
        self.prefix = prefix
        self.potentials = f"{prefix}/plant/potentials"
        self.currents = f"{prefix}/controller/currents"
        self.plans = f"{prefix}/controller/plans"
        self.applied = f"{prefix}/plant/applied"
        self.diagnostics = f"{prefix}/plant/diagnostics"
        self.events = f"{prefix}/events"
        self.runinfo = f"{prefix}/plant/runinfo"
        self.all = f"{prefix}/**"
        self.alive_all = f"{prefix}/alive/*"

    def alive(self, node: str) -> str:
        """Liveliness key of ``node``, a single chunk matched by ``alive_all``."""
        if not isinstance(node, str):
            raise TypeError(f"node must be str, got {type(node).__name__}")
        _check_chunks(node, "node name")
        if "/" in node:
            raise ValueError(f"node name {node!r} must be a single chunk, without '/'")
        return f"{self.prefix}/alive/{node}"

    def diagnostics_of(self, node: str) -> str:
        """Diagnostics key of ``node``: ``<prefix>/<node>/diagnostics`` (the plant's is ``diagnostics``)."""
        _check_chunks(node, "node name")
        return f"{self.prefix}/{node}/diagnostics"

    def node_all(self, node: str) -> str:
        """Every key a node publishes under its own name (access rules)."""
        _check_chunks(node, "node name")
        return f"{self.prefix}/{node}/**"

    def under(self, relative: str) -> str:
        """A key given relative to the prefix (e.g. ``plant/potentials``) as a full key (not checked)."""
        return f"{self.prefix}/{relative}"

    def __repr__(self) -> str:
        return f"Keys(prefix={self.prefix!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Keys) and other.prefix == self.prefix

    def __hash__(self) -> int:
        return hash(self.prefix)
