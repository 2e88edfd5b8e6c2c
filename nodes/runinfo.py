"""Asking the plant what it runs: RunInfo queries, their checks, and the config a node derives from them.

One source of truth: the plant owns the network and the resolved config; every
other node takes them from its RunInfo, or refuses to start.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import zenoh

from spikeloop.messages import DecodeError, Keys, NodeName, RunInfo, decode

from . import runtime
from .options import overrides


def runinfo_problem(info: RunInfo, regenerate: bool = True) -> str | None:
    """Why a decoded RunInfo cannot be what a plant serves (a counter name), or None.

    The bytes decoded, but the JSON inside is anyone's: it must give a valid
    config and a network whose fingerprint is the one claimed.  `regenerate`
    also draws the network from config and seed (seconds at N = 10,000).
    """
    from spikeloop import config as cfgmod
    from spikeloop.network import Network, generate

    try:
        cfg = cfgmod.from_json(info.config_json)
    except (cfgmod.ConfigError, ValueError, TypeError, AttributeError):
        return "runinfo_config"
    try:
        net = Network.from_dict(json.loads(info.network_json))
    # Untrusted JSON can break a constructor in any way; every way means the same: not a network.
    except Exception:  # noqa: BLE001
        return "runinfo_network"
    if net.fingerprint() != info.fingerprint:
        return "runinfo_fingerprint"
    nc = cfg.network
    # Sizes first: generating the network of a config claiming millions of neurons is what must not happen.
    if net.n != (len(nc.ctrl) + len(nc.v1) + len(nc.v2) or sum(nc.module_sizes)):
        return "runinfo_mismatch"
    # A private plant's network cannot be drawn again: its config and seed are withheld.
    if regenerate and not cfg.plant.private and generate(cfg, int(info.seed)).fingerprint() != info.fingerprint:
        return "runinfo_mismatch"
    return None


def runinfo_replies(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> list[tuple[str, bytes, str]]:
    """Every answer on the RunInfo key as (key, payload, encoding), one per queryable.

    Not consolidated: Zenoh's default keeps one reply per key, and two plants
    on one prefix answer on the same key.
    """
    return [
        (str(r.ok.key_expr), r.ok.payload.to_bytes(), str(r.ok.encoding))
        for r in session.get(keys.runinfo, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
        if r.ok is not None
    ]


def other_node(session: zenoh.Session, keys: Keys, node: str) -> str | None:
    """The key of a `node`'s liveliness token already on this prefix (of any run), or None."""
    for r in session.liveliness().get(keys.alive_any(node), timeout=1.0):
        if r.ok is not None:
            return str(r.ok.key_expr)
    return None


# How long a node that has the plant's RunInfo waits for that plant's liveliness token to show.
GONE_WAIT_S = 3.0


def plant_of_run_gone(plants: "runtime.Tokens", info: RunInfo, wait_s: float = GONE_WAIT_S) -> str | None:
    """Why the run `info` describes is over before this node joined it (its plant went away), or None.

    A node takes seconds between the plant's answer and its own start (a
    controller builds its model): a plant killed meanwhile, and another one
    started on the prefix, must not be taken for it.  `plants` watches the
    plants' tokens from before the RunInfo query: one-shot liveliness queries
    came back empty with the token there (through a client's link, under load).
    """
    if plants.present(info.run_id, wait_s):
        return None
    others = sorted(plants.runs())
    now = f"; a plant of another run ({', '.join(r or 'no run id' for r in others)}) is there now" if others else ""
    return (f"the plant of run {info.run_id} (network {info.fingerprint}, seed {info.seed}) went away before the run "
            f"started{now}: start this node again to join a new run")


def other_plant(session: zenoh.Session, keys: Keys) -> str | None:
    """The key of a plant's liveliness token already on this prefix, or None."""
    return other_node(session, keys, NodeName.PLANT)


# After the first answer, how long a second plant has to answer too: plants
# started together answer a few milliseconds apart.
SECOND_ANSWER_S = 0.5


def valid_runinfos(session: zenoh.Session, keys: Keys, reject=None) -> list[RunInfo]:
    """One query on the RunInfo key: every answer that is a valid RunInfo (others go to `reject(key, reason)`)."""
    infos = []
    for key, payload, encoding in runinfo_replies(session, keys):
        try:
            info = decode(payload, RunInfo, encoding=encoding)
        except DecodeError as exc:
            if reject:
                reject(key, f"decode_{exc.reason}")
            continue
        problem = runinfo_problem(info)
        if problem is None:
            infos.append(info)
        elif reject:
            reject(key, problem)
    return infos


def fetch_runinfos(
    session: zenoh.Session, keys: Keys, timeout_s: float, stop: threading.Event | None = None, reject=None, hint=None
) -> list[RunInfo]:
    """Ask the plant what it runs, retrying until one answers; [] on timeout or stop.

    Every valid answer of the first query that has one is returned: more than
    one means more than one plant on the prefix.  A reply that is not a valid
    RunInfo is skipped and passed to `reject(key, reason)`, so a stranger
    answering the query can delay the start but not choose the run.  `hint`
    (Node.hint) is called while none has answered.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        infos = valid_runinfos(session, keys, reject)
        if infos:
            (stop.wait if stop is not None else time.sleep)(SECOND_ANSWER_S)
            if stop is not None and stop.is_set():
                return []
            again = valid_runinfos(session, keys)  # a bad reply was counted once already
            return again if len(again) > len(infos) else infos
        if hint is not None:
            hint()
        time.sleep(0.1)
    return []


# Controller fields the plant enforces (spikeloop.safety): a controller may not widen them on its own.
PLANT_ENFORCED = frozenset({"controller.u_min", "controller.u_max"})


def _own(sec: str, key: str, own: tuple[str, ...]) -> bool:
    return sec in own and f"{sec}.{key}" not in PLANT_ENFORCED


def check_runinfo(args: argparse.Namespace, info: RunInfo, own: tuple[str, ...] = ()) -> str | None:
    """Why the plant's run is not the one the user asked for, or None.

    With --config/--seed the network is compared: it is what a controller or
    a recording must never silently mix up.  Every --set (and --t-end) outside
    the config sections in `own`, which this node applies itself, must
    resolve to the value the plant runs: the rest of the config is taken from
    the plant, and an override that would be dropped is refused instead.
    """
    from spikeloop import config as cfgmod
    from spikeloop.network import generate

    plant_cfg = cfgmod.from_json(info.config_json)
    for text in overrides(args):
        (sec, key), _ = cfgmod.parse_override(text)
        if _own(sec, key, own):
            continue
        # resolved as load() would (a module_sizes override drops the index lists), then compared whole
        resolved = cfgmod.with_overrides(plant_cfg, [text])
        mine, theirs = getattr(getattr(resolved, sec), key), getattr(getattr(plant_cfg, sec), key)
        if mine != theirs:
            who = "enforces" if f"{sec}.{key}" in PLANT_ENFORCED else "sets"
            return f"--set {text}: the plant runs {sec}.{key} = {theirs!r}, and only the plant {who} it"
        if resolved != plant_cfg:
            return f"--set {text}: it would change more of the run than {sec}.{key}, which only the plant sets"
    if getattr(args, "config", None) is None and getattr(args, "seed", None) is None:
        return None
    if plant_cfg.plant.private:
        return "the plant is private: its network cannot be checked against --config / --seed; leave them out"
    cfg = cfgmod.load(args.config, overrides(args)) if args.config is not None else plant_cfg
    seed = args.seed if args.seed is not None else int(info.seed)
    mine = generate(cfg, seed).fingerprint()
    if mine != info.fingerprint:
        return (
            f"network mismatch: --config {args.config or '(plant)'} --seed {seed} gives fingerprint {mine}, "
            f"the plant runs {info.fingerprint} (seed {info.seed}); refusing to join a different network"
        )
    return None


def precheck(args: argparse.Namespace) -> None:
    """What a node that takes its run from the plant can check of its own options before it waits
    for one: --config loads (with the --set list), or each --set names a known field; ConfigError if not."""
    from spikeloop import config as cfgmod

    if getattr(args, "config", None) is not None:
        cfgmod.load(args.config, overrides(args))
        return
    for text in overrides(args):
        cfgmod.check_override(text)


def local_config(args: argparse.Namespace, info: RunInfo, own: tuple[str, ...]):
    """The plant's config with this node's own --set overrides (sections in `own`) applied."""
    from spikeloop import config as cfgmod

    data = cfgmod.from_json(info.config_json).to_dict()
    for text in overrides(args):
        (sec, key), value = cfgmod.parse_override(text)
        if _own(sec, key, own):
            data.setdefault(sec, {})[key] = value
    return cfgmod.from_dict(data)


def plant_runinfo(
    session: zenoh.Session, keys: Keys, args: argparse.Namespace, stop, reject, log, own: tuple[str, ...] = (),
    hint=None,
) -> RunInfo | int:
    """The plant's RunInfo, checked against --config/--seed/--set; or the exit status when there is none.

    Two plants answering on one prefix is an error: their potentials would
    interleave and this node's currents would reach both.
    """
    log(f"asking the plant on {keys.runinfo} (up to {args.wait_timeout:g} s)")
    infos = fetch_runinfos(session, keys, args.wait_timeout, stop, reject, hint)
    if not infos:
        if stop.is_set():
            log("stopped by signal before the plant answered")
            return 0
        log(f"error: no plant answered on {keys.runinfo} within {args.wait_timeout:g} s")
        return 1
    if len(infos) > 1:
        seeds = ", ".join(f"seed {i.seed} network {i.fingerprint}" for i in infos)
        log(f"error: {len(infos)} plants answer on {keys.runinfo} ({seeds}); refusing to proceed: one plant per --prefix")
        return 1
    info = infos[0]
    log(f"the plant answered: run {info.run_id or '(no run id)'}, network {info.fingerprint}, seed {info.seed}")
    from spikeloop.config import ConfigError

    try:
        problem = check_runinfo(args, info, own)
    except ConfigError as exc:
        problem = str(exc)
    if problem:
        log(f"error: {problem}")
        return 1
    return info
