"""Zenoh key expressions of spikeloop, all below one configurable prefix.

Several independent runs can share a zenoh network by giving each its own
prefix (e.g. ``lab/run7``).
"""

from __future__ import annotations

import secrets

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


def new_run_id(fingerprint: str) -> str:
    """A run id: the network's fingerprint and 48 random bits, a single key chunk.

    The random part tells two runs of one network apart (a plant restarted
    with the same seed is another run); the fingerprint lets a person reading
    a log see which network a run id belongs to.
    """
    _check_chunks(fingerprint or "run", "fingerprint")
    return f"{fingerprint or 'run'}-{secrets.token_hex(6)}"


def _check_single_chunk(text: str, what: str) -> None:
    if not isinstance(text, str):
        raise TypeError(f"{what} must be str, got {type(text).__name__}")
    _check_chunks(text, what)
    if "/" in text:
        raise ValueError(f"{what} {text!r} must be a single chunk, without '/'")


class Keys:
    """The key expressions of one spikeloop run.

    potentials   plant -> controller: Potentials, every step
    currents     controller -> plant: Currents requested for a step
    plans        controller -> plant: Plan, for the plant's executor (clock.executor = "plant")
    applied      plant: Currents actually applied at a step
    diagnostics  plant: Diagnostics counters (diagnostics_of(node) for any node's)
    events       any node: Event (the node name is inside the message)
    runinfo      plant: RunInfo, published once at start and served by a queryable
    alive(node, run_id)  liveliness token of a node, bound to a run when it names one:
                 ``<prefix>/alive/<node>/<run_id>`` (``<prefix>/alive/<node>`` without)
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
        self.alive_all = f"{prefix}/alive/**"

    def alive(self, node: str, run_id: str = "") -> str:
        """Liveliness key of ``node`` (bound to run ``run_id`` when given), matched by ``alive_all``."""
        _check_single_chunk(node, "node name")
        if not run_id:
            return f"{self.prefix}/alive/{node}"
        _check_single_chunk(run_id, "run id")
        return f"{self.prefix}/alive/{node}/{run_id}"

    def alive_any(self, node: str) -> str:
        """The liveliness tokens of ``node`` whatever run they are bound to (or none)."""
        return f"{self.alive(node)}/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(node, run id or "") of a liveliness key of this prefix, or None for any other key."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        if len(parts) > 2 or not parts[0]:
            return None
        return parts[0], parts[1] if len(parts) == 2 else ""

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
