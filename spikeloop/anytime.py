"""The anytime controller: an executor that answers every step from the plan it holds.

A plant on a real-time clock does not wait: a step is 1 ms, a search of the
exact model takes tens to hundreds of ms.  So answering and planning are split:

* the **executor** (``AnytimeController``) answers step k with the entry for k
  of the plan it holds, or zero current where it holds none, without waiting;
* the **planner** (``PlanSearch``, run in-line, in a worker process or
  anywhere else that takes a ``Request`` and returns a ``Plan``) searches
  concurrently and hands back plans that the executor swaps in.

Every plan is indexed by absolute control step: a plan made for steps
[s0, s0 + H) is only ever applied to those steps.  Its search starts from the
state predicted for s0 (delay compensation, as in real-time iteration MPC):
the executor sends the latest observation (step k_obs) and the inputs it has
already committed for k_obs .. s0 - 1, the planner rolls the exact model
forward through them (or, where the executor holds the prediction of those
steps from the plan in use, it sends that: the same values on the nominal
plant, where the model is the plant bit for bit).  s0 lies far enough ahead
(the measured planning time, with a margin) that the plan arrives before
step s0 is answered; one that
arrives later is discarded, never shifted onto other steps.  A plan is also
discarded when the plant left the path the plan was predicted from, which the
executor sees by comparing the observations since k_obs with the plan's
prediction.

Plans cover schedule periods (2 T_s: V1 targeted, then V2) and are scored per
period by Table I's criterion, so on long runs every period is a task of its
own.  The planner stays one period ahead: while period p runs, the plan for
p + 1 is made from the state predicted for its first step.  On the nominal
plant the prediction is exact and nothing else needs re-planning; a deviation
(a held or zeroed input, a model mismatch) triggers a plan from k + delay.
Each search first scores the cheap candidates (the previous period's plan at
the same phase, the held plan) in one batched rollout and returns at once when
one already meets the criterion; otherwise it runs the cross-entropy search of
the ``default`` controller and stops as soon as the criterion holds.

In lock-step (and in ``spikeloop evaluate``) the planner runs in-line with a
delay of zero (or ``controller.anytime_delay``): the plan for a step is ready
before the step is answered, which is this controller without time pressure,
deterministic for a seed.  If the planner fails, the executor drops every
plan it holds and answers zero from then on (``failed`` says why): stale
stimulation is worse than none.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from . import izhikevich as izh
from .config import Config, ConfigError, unheld_bounds
from .network import Network
from .objective import targets_v1


@dataclass
class Request:
    rid: int
    k_obs: int  # step of the observation the plan is predicted from
    v: np.ndarray  # observed v[k_obs]
    u: np.ndarray  # reconstructed u[k_obs]
    committed: np.ndarray  # (s0 - k_obs, n_ctrl): the inputs of steps k_obs .. s0 - 1
    seen: np.ndarray  # (4,) fires observed in period(s0) up to k_obs: V1, V2 in I1; V1, V2 in I2
    s0: int  # first step the plan is for
    horizon: int
    warm: list[np.ndarray]  # (horizon, n_ctrl) candidates scored before any search
    candidates: int
    rounds: int  # search rounds at most, per period searched
    # steps from s0 the executor commits (0: the whole horizon); past them the plan is lookahead
    commit: int = 0
    # wall time the search may take, in seconds (0: no limit but rounds)
    budget_s: float = 0.0
    # the executor's prediction of v, u at k_obs + 1 .. s0 through the committed inputs, where it
    # holds one (the plant on the predicted path): spares the planner that rollout
    ahead: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class Plan:
    rid: int
    k_obs: int
    s0: int
    currents: np.ndarray  # (horizon, n_ctrl): inputs of steps s0 .. s0 + horizon - 1
    pred_v: np.ndarray  # (s0 + horizon - k_obs, n): predicted v at steps k_obs + 1 .. s0 + horizon
    pred_u: np.ndarray
    meets: bool  # the whole periods it covers meet Table I's criterion on the model
    rounds: int  # search rounds run (0: a warm candidate was good enough)
    solve_s: float
    cut: bool = False  # the time budget stopped a period's search short of its rounds and of the criterion


class PlannerFailed(Exception):
    """The planner is gone or raised; the message says why."""


class PlanSearch:
    """Delay-compensated start state, then a per-period search on the exact model."""

    def __init__(self, cfg: Config, net: Network, seed: int):
        from .mpc import Model  # the exact numpy rollout the default MPC uses

        self.cfg, self.net = cfg, net
        self.model = Model(cfg, net)
        # Not held below rest: on the real-time clock the hold measured worse (more late steps, no
        # more periods won; README.md, "Real-time control"), so [max(u_min, 0), u_max] as before.
        self.lo, self.hi = unheld_bounds(cfg)
        self.period, self.k_end = 2 * cfg.switch_step, cfg.n_steps
        self.rng = np.random.default_rng([int(seed), int(cfg.controller.seed_offset), 1])
        # wall time of one search round per step of horizon, as this process measures it (contention
        # included); 0 until a round has run
        self.round_step_s = 0.0

    def start_state(self, req: Request) -> tuple[np.ndarray, np.ndarray]:
        """Predicted v, u at k_obs + 1 .. s0 through the committed inputs: (s0 - k_obs, n) each."""
        if req.ahead is not None:
            return req.ahead
        if req.committed.shape[0] == 0:
            n = req.v.size
            return np.empty((0, n)), np.empty((0, n))
        return self.model.trajectory(req.v, req.u, req.committed)

    def solve(self, req: Request) -> Plan:
        """The plan for req: one search per committed period, each from the state the previous leaves.

        A plan committing several periods (planning slower than a period) is
        searched period by period, each with the next period as lookahead, in
        the order the plant will run them: one search over all of them at once
        must find every period's inputs together, which the same rounds do
        not.  A first period of less than half a period is searched with the
        next one.  With a time budget (req.budget_s), what is left of it is
        shared evenly by the periods still to search, and a period stops its
        rounds when the next one would not fit its share; where the budget
        does not fit one round per period, the plan is one search as a whole.
        """
        t0 = time.perf_counter()
        m = self.model
        pv, pu = self.start_state(req)
        v0, u0 = (pv[-1], pu[-1]) if pv.shape[0] else (req.v, req.u)
        per, end, nc = self.period, req.s0 + req.horizon, self.net.ctrl.size
        commit_end = req.s0 + (req.commit or req.horizon)
        assert 0 < commit_end - req.s0 <= req.horizon, "a plan commits 1 .. horizon steps"
        first_cut = (int(period_of(req.s0, per, self.k_end)) + 1) * per
        if first_cut - req.s0 < per // 2:  # the tail of a period goes with the next, as the executor commits it
            first_cut += per
        cuts = [req.s0] + list(range(first_cut, commit_end, per))

        def bounds(j):  # segment j: steps [a, b) kept (the last keeps its lookahead too), searched over [a, stop)
            last = j == len(cuts) - 1
            b = commit_end if last else cuts[j + 1]
            return cuts[j], b, end if last else min(b + per, end), last

        if req.budget_s and self.round_step_s:
            # Each period searched costs a rollout of the warm candidates and one of the state it
            # leaves, whatever its rounds.  Where the budget does not fit a round per period (a
            # planner starved of CPU), one search over the whole plan costs less, as before
            # (paper-n15, 12 s real time: 1-5 % of the steps without input, against 0.1-1 %).
            hz_sum = sum(stop - a for a, _, stop, _ in map(bounds, range(len(cuts))))
            if self.round_step_s * hz_sum > req.budget_s:
                cuts = [req.s0]
        plan = np.empty((req.horizon, nc))
        tvs, tus = [], []
        rounds, cut = 0, False
        v, u = v0, u0
        for j in range(len(cuts)):
            a, b, stop, last = bounds(j)
            warm = [w[a - req.s0: stop - req.s0] for w in req.warm]
            if j:  # a period boundary: the fires of v[a] open the period's count
                f = izh.fired(v, m.p)
                seen = np.zeros(4)
                col = 0 if targets_v1(a, self.cfg.switch_step, self.k_end) else 2
                seen[col], seen[col + 1] = f[self.net.v1].sum(), f[self.net.v2].sum()
                sub = Request(req.rid, a, v, u, np.empty((0, nc)), seen, a, stop - a, warm, req.candidates,
                              req.rounds)
            else:
                sub = Request(req.rid, req.k_obs, req.v, req.u, req.committed, req.seen, a, stop - a, warm,
                              req.candidates, req.rounds)
            until = None
            if req.budget_s:
                now = time.perf_counter()
                until = now + (t0 + req.budget_s - now) / (len(cuts) - j)
            best, r, stopped = self._segment(sub, v, u, pv if j == 0 else np.empty((0, v.size)), until)
            rounds += r
            cut = cut or stopped
            keep = best if last else best[: b - a]
            plan[a - req.s0: a - req.s0 + keep.shape[0]] = keep
            tv, tu = m.trajectory(v, u, keep)
            tvs.append(tv)
            tus.append(tu)
            v, u = tv[-1], tu[-1]
        tv, tu = np.concatenate(tvs), np.concatenate(tus)
        whole = Request(req.rid, req.k_obs, req.v, req.u, req.committed, req.seen, req.s0, req.horizon, [],
                        req.candidates, req.rounds)
        fires = (izh.fired(tv, m.p) @ m.count)[None]
        meets = bool(PeriodScore(self.cfg, self.net, whole, pv)(fires)[1][0])
        return Plan(
            req.rid, req.k_obs, req.s0, plan, np.concatenate([pv, tv]), np.concatenate([pu, tu]), meets, rounds,
            time.perf_counter() - t0, cut,
        )

    def _segment(self, req: Request, v0, u0, pred_v, until: float | None):
        """The best plan of req's horizon from v0, u0: warm candidates, then search rounds.

        Returns (plan, rounds run, stopped by `until` short of the criterion and of req.rounds).
        """
        score = PeriodScore(self.cfg, self.net, req, pred_v)
        hz, nc = req.horizon, self.net.ctrl.size
        warm = np.stack(req.warm) if req.warm else np.full((1, hz, nc), self.lo)
        s, meets = score(self.model.fires_exact(v0, u0, warm))
        i = int(np.argmax(s))
        best, best_s, ok = warm[i].copy(), float(s[i]), bool(meets[i])
        rounds, stopped = 0, False
        if not ok and req.rounds > 0:
            best, best_s, ok, rounds, stopped = self._search(v0, u0, best, best_s, score, req, until)
        return best, rounds, stopped

    def _search(self, v0, u0, best, best_s, score, req: Request, until: float | None):
        """The default MPC's cross-entropy search, stopped once the best plan meets the criterion.

        With `until` (a perf_counter time), no round starts that the measured
        cost of a round (per step of horizon, this process's recent rounds)
        says would end after it.
        """
        c = self.cfg.controller
        lo, hi = self.lo, self.hi
        hz, nc = best.shape
        # a start that drives nothing (all at the bound) tells nothing: sample every entry evenly
        on = np.clip(0.15 + 0.7 * (best > (lo + hi) / 2), 0.0, 1.0) if (best > lo).any() else np.full((hz, nc), 0.5)
        mean, sd = lo + on * (hi - lo), np.full((hz, nc), (hi - lo) / 4)
        n_elite = max(2, int(round(c.elite_fraction * req.candidates)))
        ok = stopped = False
        r = 0
        while r < req.rounds and not ok:
            if until is not None and time.perf_counter() + self.round_step_s * hz > until:
                stopped = True
                break
            r += 1
            t_round = time.perf_counter()
            nb = req.candidates // 2
            binary = np.where(self.rng.random((nb, hz, nc)) < on, hi, lo)
            cont = np.clip(mean + sd * self.rng.standard_normal((req.candidates - nb, hz, nc)), lo, hi)
            plans = np.concatenate([best[None], binary, cont])
            s, meets = score(self.model.fires_exact(v0, u0, plans))
            order = np.argsort(-s, kind="stable")
            if s[order[0]] > best_s:
                best, best_s, ok = plans[order[0]].copy(), float(s[order[0]]), bool(meets[order[0]])
            elite = plans[order[:n_elite]]
            on = np.clip(0.7 * (elite > (lo + hi) / 2).mean(0) + 0.3 * on, 0.05, 0.95)
            mean, sd = elite.mean(0), np.maximum(elite.std(0), (hi - lo) / 20)
            took = (time.perf_counter() - t_round) / hz
            self.round_step_s = took if self.round_step_s == 0 else 0.7 * self.round_step_s + 0.3 * took
        return best, best_s, ok, r, stopped


def period_of(k, period: int, k_end: int):
    """Schedule period of step k; v[k_end] closes the last period (Table I's closed I2)."""
    return np.minimum(np.asarray(k), k_end - 1) // period


class PeriodScore:
    """Score plans by Table I's criterion per schedule period, on the predicted fires."""

    def __init__(self, cfg: Config, net: Network, req: Request, pred_v: np.ndarray):
        self.w = cfg.controller.violation_weight
        per, ke, ks = 2 * cfg.switch_step, cfg.n_steps, cfg.switch_step
        prm = izh.params_from(cfg)
        p0 = int(period_of(req.s0, per, ke))
        steps = req.s0 + 1 + np.arange(req.horizon)
        rel = period_of(steps, per, ke) - p0
        i1 = targets_v1(steps, ks, ke)
        n_p = int(rel.max()) + 1 if rel.size else 1
        self.seen = np.zeros((n_p, 4))
        self.seen[0] = req.seen
        # fires the committed inputs lead to, from k_obs + 1 to s0, in the plan's first period
        for j, kk in enumerate(range(req.k_obs + 1, req.s0 + 1)):
            if int(period_of(kk, per, ke)) == p0:
                f = izh.fired(pred_v[j], prm)
                col = 0 if targets_v1(kk, ks, ke) else 2
                self.seen[0, col] += f[net.v1].sum()
                self.seen[0, col + 1] += f[net.v2].sum()
        self.masks = [(p, col, (rel == p) & (i1 if col == 0 else ~i1)) for p in range(n_p) for col in (0, 2)]
        last = [min((p0 + p + 1) * per - 1, ke) if p0 + p + 1 < math.ceil(ke / per) else ke for p in range(n_p)]
        # the criterion is asked of every whole period the plan covers, the lookahead's too: a
        # search stopped once only the committed one met it left the next period worse (paper-n15
        # seeds 5:15, lock-step, 1 s: 27 -> 23 % of periods)
        self.full = np.array([lp <= req.s0 + req.horizon for lp in last])

    def __call__(self, fires: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """fires (B, H, 2) -> (score (B,), meets (B,))."""
        f = np.broadcast_to(self.seen, (fires.shape[0], *self.seen.shape)).copy()
        for p, col, mask in self.masks:
            f[:, p, col:col + 2] += fires[:, mask].sum(1)
        objective = (f[..., 0] - f[..., 1] + f[..., 3] - f[..., 2]).sum(1)
        short = (
            np.maximum(0.0, 2 * f[..., 1] - f[..., 0]) + np.maximum(0.0, 2 * f[..., 2] - f[..., 3])
            + (f[..., 0] == 0) + (f[..., 3] == 0)
        )
        meets = (short[:, self.full] == 0).all(1) if self.full.any() else np.zeros(fires.shape[0], bool)
        return objective - self.w * short.sum(1), meets


def plan_age_stats(counts: dict[str, int]) -> dict:
    """Percentiles of the plan age (steps from a plan's observation to the step it answered).

    `counts` are an executor's counters: ``plan_age.<steps>`` per answer from
    a plan, ``unplanned`` per answer of zero without one.
    """
    ages = {int(k.split(".", 1)[1]): v for k, v in counts.items() if k.startswith("plan_age.")}
    out: dict = {"n": int(sum(ages.values())), "unplanned": int(counts.get("unplanned", 0))}
    if ages:
        a = np.repeat(np.array(list(ages), dtype=float), list(ages.values()))
        p50, p90, p99 = np.percentile(a, [50, 90, 99])
        out.update(p50=float(p50), p90=float(p90), p99=float(p99), max=int(a.max()))
    return out


def render_plan_age(s: dict) -> str:
    if not s.get("n"):
        return f"plan age: no answer from a plan ({s.get('unplanned', 0)} answered zero without one)"
    return (
        f"plan age [steps] over {s['n']} answers: p50 {s['p50']:g}  p90 {s['p90']:g}  p99 {s['p99']:g}  "
        f"max {s['max']}; {s['unplanned']} answered zero without a plan"
    )


# -- planners ---------------------------------------------------------------


class InlinePlanner:
    """Plans at once, in the caller's thread: lock-step and in-process runs."""

    sync = True

    def __init__(self, search: PlanSearch):
        self.search = search
        self.done: list[Plan] = []

    def submit(self, req: Request) -> None:
        self.done.append(self.search.solve(req))

    def poll(self) -> list[Plan]:
        out, self.done = self.done, []
        return out

    def close(self) -> None:
        pass


def _worker(conn, cfg_json: str, net_dict: dict, seed: int, nice: int) -> None:
    # Started with SIGINT blocked (ProcessPlanner); ignored from here on, the
    # pending one discarded: the threads torch starts would take it otherwise.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    from . import config as cfgmod
    from .model import ModelNetwork

    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    try:
        # a model (per-edge weights, per-neuron parameters) crosses as its MODEL.json form
        net = (ModelNetwork if "weights" in net_dict else Network).from_dict(net_dict)
        search = PlanSearch(cfgmod.from_json(cfg_json), net, seed)
        conn.send(("ready", None))
        while True:
            req = conn.recv()
            if req is None:
                return
            conn.send(("plan", search.solve(req)))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):  # the executor went away (killed, say): nothing to tell
        return
    except Exception as exc:  # the executor reports it and falls back to zero current
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except (BrokenPipeError, EOFError, OSError):
            return


class ProcessPlanner:
    """PlanSearch in a worker process (spawned: no Zenoh session, no GIL shared with the executor).

    The worker runs at a lower priority (`nice`), so on a small machine the
    plant, the executor and the recorder, which have deadlines, come first.
    """

    sync = False

    def __init__(self, cfg: Config, net: Network, seed: int, nice: int = 10, timeout_s: float = 120.0):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        # one BLAS thread: the machine's cores belong to the nodes with deadlines
        saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update(dict.fromkeys(saved, "1"))
        # Ctrl-C reaches the whole process group; the worker must not die of it
        # mid-import (a traceback, and a run that exits 1, not 130): it starts
        # with SIGINT blocked, which it keeps across exec, then ignores it, and
        # this process ends it.  Blocked, not ignored, here: a Ctrl-C meanwhile
        # stays pending for this process.
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self.proc = ctx.Process(
                target=_worker, args=(child, cfg.to_json(), net.to_dict(), int(seed), nice), daemon=True,
                name="spikeloop-planner",
            )
            self.proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        try:
            if not self.conn.poll(timeout_s):
                raise PlannerFailed(f"the planner process did not start within {timeout_s:g} s")
            self._check(self.conn.recv())
        except (EOFError, OSError):
            self.close()
            raise PlannerFailed(f"the planner process exited while starting (status {self.proc.exitcode})") from None
        except PlannerFailed:
            self.close()
            raise

    def _check(self, msg):
        kind, body = msg
        if kind == "error":
            raise PlannerFailed(f"the planner raised {body}")
        return body

    def submit(self, req: Request) -> None:
        try:
            self.conn.send(req)
        except (BrokenPipeError, OSError) as exc:
            raise PlannerFailed(f"the planner process is gone ({exc})") from None

    def poll(self) -> list[Plan]:
        out = []
        try:
            while self.conn.poll():
                out.append(self._check(self.conn.recv()))
        except (EOFError, OSError):
            raise PlannerFailed(f"the planner process exited (status {self.proc.exitcode})") from None
        if not out and not self.proc.is_alive():
            raise PlannerFailed(f"the planner process exited (status {self.proc.exitcode})")
        return out

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2.0)
        self.conn.close()


# -- the executor -----------------------------------------------------------

# Real time: s0 lies DELAY_FACTOR x the recent worst planning time ahead, plus
# DELAY_MARGIN steps for the hand-over (the plan must be installed before s0's
# Potentials are answered).
DELAY_FACTOR = 1.5
DELAY_MARGIN = 2
RECENT_PLANS = 16
# From this many recent plan times on, the delay ignores the single worst where
# it is over OUTLIER_RATIO times the next.
OUTLIER_AFTER = 4
OUTLIER_RATIO = 3.0
# Periods planned past the committed one.  Without it a plan happily leaves
# the next period a network ignited beyond control (paper-n15, seeds 0:3, 10
# periods each, lock-step: 7 -> 14 successful periods of 30).
LOOKAHEAD = 1
# A longer plan costs proportionally more to make, which lengthens the delay
# and so the next plan: uncapped, that loop diverged on a loaded machine
# (paper-n15, 8 s real time: 6 plans, plan ages over 2,000 steps).
MAX_PERIODS = 3
# Executor next to the plant (clock.executor = "plant"): steps the plant may
# take between the controller's latest observation and a plan's arrival there
# (Potentials and Plan in flight, the controller's backlog).  A plan for a step
# that close is not published, and the delay includes it.
PLAN_TRANSIT = 2


class AnytimeController:
    """Answers from the held plan; plans are requested from, and swapped in from, a planner."""

    name = "anytime"

    def __init__(self, cfg: Config, net: Network, seed: int, planner=None, step_s: float | None = None):
        self.cfg, self.net, self.seed = cfg, net, seed
        self.planner = planner if planner is not None else InlinePlanner(PlanSearch(cfg, net, seed))
        self.sync = self.planner.sync
        self.period, self.k_end = 2 * cfg.switch_step, cfg.n_steps
        # wall time of one plant step, to turn planning times into steps
        self.step_s = step_s if step_s is not None else cfg.neuron.dt / cfg.clock.speed / 1e3
        self.first_delay = 0 if self.sync else 1000
        self.tol = cfg.controller.event_tolerance
        self.p = izh.params_from(cfg)
        self.on_count = None  # optional callback(name) for a node's counters
        # 0: this object answers every step (answer).  PLAN_TRANSIT: it publishes
        # its plans to the plant's executor (observe_ahead) and answers nothing.
        self.transit = 0
        # with the plant's executor and clock.start_on_plan: the plant waits at
        # the first control step for a plan made for it, so the first plan has
        # no delay and nothing the plant did can have overtaken it
        self.start_on_plan = False
        # controller.anytime_delay: steps ahead of every plan after the first,
        # in place of the measured delay (lock-step with real-time plan ages)
        self.fixed_delay: int | None = cfg.controller.anytime_delay or None
        if self.fixed_delay and not self.sync:
            # on a real-time clock a fixed delay would not track the planning time: plans late, steps unplanned
            raise ConfigError("controller.anytime_delay is for lock-step runs (on the real-time clock the "
                              "delay is measured); leave it 0")
        self.reset()

    def reset(self) -> None:
        nc = self.net.ctrl.size
        self.zero = np.zeros(nc)
        self.schedule: dict[int, tuple[np.ndarray, int]] = {}  # step -> (currents, k_obs of its plan)
        self.pred: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # step -> predicted (v, u)
        self.obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # recent observations
        self.seen: dict[int, np.ndarray] = {}  # period -> observed fires (4,)
        self.end = 0  # the schedule holds entries for steps < end
        self.outstanding: tuple[int, float, bool, int] | None = None  # (rid, submitted at, first plan, k_obs)
        self.rid = 0
        self.installed = 0
        self.replan = True
        self.answered = -1
        self.latest = -1
        self.plan_times: deque[float] = deque(maxlen=RECENT_PLANS)
        self.failed: str | None = None
        self.counts: dict[str, int] = {}
        self.last_age: int | None = None

    def count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1
        if self.on_count is not None:
            self.on_count(name)

    # -- observing ----------------------------------------------------------

    def observe(self, k: int, v: np.ndarray, u: np.ndarray) -> None:
        """Every observed step, answered or not."""
        v, u = np.asarray(v, dtype=np.float64), np.asarray(u, dtype=np.float64)
        self.latest = k
        self.obs[k] = (v, u)
        p = int(period_of(k, self.period, self.k_end))
        f = izh.fired(v, self.p)
        col = 0 if targets_v1(k, self.cfg.switch_step, self.k_end) else 2
        seen = self.seen.setdefault(p, np.zeros(4))
        seen[col] += f[self.net.v1].sum()
        seen[col + 1] += f[self.net.v2].sum()
        pr = self.pred.get(k)
        if pr is None or max(np.abs(v - pr[0]).max(), np.abs(u - pr[1]).max()) > self.tol:
            if pr is not None:
                self.count("deviations")
            # the predictions past k were made for a path the plant is not on
            self.pred.clear()
            self.replan = True
        old = k - 3 * self.period
        if self.outstanding is not None:  # its plan is checked against the observations since its k_obs
            old = min(old, self.outstanding[3])
        for d in (self.obs, self.schedule):
            for s in [s for s in d if s < old]:
                del d[s]
        for q in [q for q in self.seen if q < p - 1]:
            del self.seen[q]

    # -- plans in -----------------------------------------------------------

    def delay(self) -> int:
        if self.fixed_delay is not None and self.installed:
            return self.fixed_delay
        if self.sync:
            return 0
        if not self.installed:
            # the first search is the large one, unless the plant waits for it
            return 0 if self.start_on_plan else self.first_delay
        if not self.plan_times:  # the first plan's time went into first_delay
            return self.first_delay
        # The worst recent plan time, unless it is a lone outlier: a single plan
        # starved for seconds (a busy machine, the niced planner) would push the
        # next 16 plans seconds ahead, every step until then without input, and
        # past the end of a short run no plan at all.  Ordinary spread is kept:
        # the second-worst in every case made shorter delays, and its one 60 s
        # acceptance run lost more steps (6/10 runs within 0.1 %, against 8/10).
        times = sorted(self.plan_times)
        took = times[-1]
        if len(times) >= OUTLIER_AFTER and took > OUTLIER_RATIO * times[-2]:
            took = times[-2]
        return int(math.ceil(DELAY_FACTOR * took / self.step_s)) + DELAY_MARGIN + self.transit

    def calibrate(self) -> float:
        """Time one full search from rest (before the plant starts) to set the first plan's delay."""
        prm = self.p
        n, nc, per = self.net.n, self.net.ctrl.size, self.period
        hz = min(2 * per, self.k_end)
        c = self.cfg.controller
        req = Request(0, 0, np.full(n, prm.c), np.full(n, prm.b * prm.c), np.empty((0, nc)), np.zeros(4), 0, hz, [],
                      c.anytime_candidates, c.anytime_rounds, min(per, hz))
        t0 = time.monotonic()
        self.planner.submit(req)
        while not self.planner.poll():
            time.sleep(0.005)
        took = time.monotonic() - t0
        self.first_delay = int(math.ceil(2 * took / self.step_s)) + DELAY_MARGIN
        return took

    def collect(self) -> list[Plan]:
        """Swap in the plans the planner finished; returns those installed."""
        done: list[Plan] = []
        if self.failed is not None:
            return done
        try:
            plans = self.planner.poll()
        except PlannerFailed as exc:
            self.fail(str(exc))
            return done
        for plan in plans:
            if self.outstanding is None or plan.rid != self.outstanding[0]:
                continue
            rid, at, first, _ = self.outstanding
            took = time.monotonic() - at
            if plan.cut:
                self.count("plans_cut")
            if first and not self.start_on_plan:
                # it had no measured delay of its own; the next first plan gets one
                self.first_delay = max(self.first_delay, int(math.ceil(DELAY_FACTOR * took / self.step_s)) + DELAY_MARGIN)
            else:
                # the plan the plant waited for is an ordinary one, within the budget: the next
                # plan's delay is measured from it (the calibrated first_delay, a search without
                # a budget, left the plant 70 steps without input after the first plan)
                self.plan_times.append(took)
            self.outstanding = None
            if self.install(plan):
                done.append(plan)
        return done

    def install(self, plan: Plan) -> bool:
        if plan.s0 <= self.answered:
            # too late for its first step: its start state assumed inputs that
            # were never applied, so it cannot be moved onto later steps
            self.count("plans_late")
            self.replan = True
            return False
        # the observations since k_obs must lie on the plan's predicted path
        for s in range(plan.k_obs + 1, min(self.latest, plan.s0) + 1):
            o = self.obs.get(s)
            j = s - plan.k_obs - 1
            if o is None or max(np.abs(o[0] - plan.pred_v[j]).max(), np.abs(o[1] - plan.pred_u[j]).max()) > self.tol:
                self.count("plans_stale")
                self.replan = True
                return False
        for s in [s for s in self.schedule if s >= plan.s0]:
            del self.schedule[s]
        self.pred = {plan.k_obs + 1 + j: (plan.pred_v[j], plan.pred_u[j]) for j in range(plan.pred_v.shape[0])}
        for j in range(plan.currents.shape[0]):
            self.schedule[plan.s0 + j] = (plan.currents[j], plan.k_obs)
        # entries past the committed part stay as a fallback and warm start; the next plan replaces them
        self.end = min(plan.s0 + plan.currents.shape[0], self.commit_end)
        self.installed += 1
        self.replan = False
        self.count("plans_installed")
        if not plan.meets:
            self.count("plans_short")
        return True

    def fail(self, why: str) -> None:
        self.failed = why
        self.schedule.clear()
        self.pred.clear()
        self.end = 0
        self.count("planner_failed")

    # -- requests out -------------------------------------------------------

    def budget_for(self, commit: int) -> float:
        """Search time for a plan committing `commit` steps, in seconds (0: no limit).

        controller.anytime_budget x the real time of the steps it commits: a
        plan must be ready before the one in use runs out.
        """
        c = self.cfg.controller
        if self.sync or not c.anytime_budget:
            return 0.0
        return c.anytime_budget * commit * self.step_s

    def maybe_request(self, k: int) -> None:
        if self.failed is not None or self.outstanding is not None:
            return
        d = self.delay()
        if self.replan:
            s0 = k + d
        elif self.end < min(k + d + self.period, self.k_end):
            s0 = max(self.end, k + d)
        else:
            return
        if s0 >= self.k_end:
            return
        per = self.period
        # to the end of s0's period (what gets committed) and on through the
        # next one (LOOKAHEAD): a plan must not leave the next period a network
        # it cannot control
        stop = (int(period_of(s0, per, self.k_end)) + 1) * per
        if stop - s0 < per // 2:
            stop += per
        # A plan must last until the next one lands, about a delay later: with
        # planning slower than a period, each plan commits several periods.
        # The plan the plant waits for has no delay, but the next one has the
        # first plan's (a first plan of one period left the plant 60-110 steps
        # without input, paper-n15, real time).
        if d:
            stop += per * min(MAX_PERIODS - 1, d // per)
        else:  # the first plan lasts until the second can land: as many periods as that takes, uncapped
            reach = (self.fixed_delay or 0) if self.sync else self.first_delay
            stop += per * -(-reach // per)
        stop = min(stop, self.k_end)
        self.commit_end = stop
        stop = min(stop + LOOKAHEAD * per, self.k_end)
        hz = stop - s0
        nc = self.net.ctrl.size
        committed = np.array([self.schedule.get(s, (self.zero,))[0] for s in range(k, s0)]).reshape(s0 - k, nc)
        warm = []
        prev = [self.schedule.get(s) for s in range(s0 - per, s0 - per + hz)]
        if all(e is not None for e in prev):
            warm.append(np.array([e[0] for e in prev]))
        held = [self.schedule.get(s) for s in range(s0, s0 + hz)]
        if all(e is not None for e in held):
            warm.append(np.array([e[0] for e in held]))
        first = self.installed == 0
        p0 = int(period_of(s0, per, self.k_end))
        seen = self.seen.get(p0, np.zeros(4)).copy() if int(period_of(k, per, self.k_end)) == p0 else np.zeros(4)
        v, u = self.obs[k]
        self.rid += 1
        c = self.cfg.controller
        # the prediction is exact on the nominal plant: under a plan up to 160 steps ahead, its
        # rollout through the committed inputs was the largest fixed cost of a real-time plan
        ahead = None
        if s0 > k and all(s in self.pred for s in range(k + 1, s0 + 1)):
            ahead = (np.array([self.pred[s][0] for s in range(k + 1, s0 + 1)]),
                     np.array([self.pred[s][1] for s in range(k + 1, s0 + 1)]))
        req = Request(self.rid, k, v, u, committed, seen, s0, hz, warm, c.anytime_candidates, c.anytime_rounds,
                      self.commit_end - s0, self.budget_for(self.commit_end - s0), ahead)
        self.outstanding = (self.rid, time.monotonic(), first, k)
        self.count("plans_requested")
        try:
            self.planner.submit(req)
        except PlannerFailed as exc:
            self.fail(str(exc))

    # -- answering ----------------------------------------------------------

    def answer(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The currents for step k, from the plan held now: never waits for a solve."""
        self.observe(k, v, u)
        self.collect()
        if self.sync:
            self.maybe_request(k)
            self.collect()
        self.answered = k
        e = self.schedule.get(k)
        if e is None:
            self.last_age = None
            self.count("unplanned")
            return self.zero.copy()
        self.last_age = k - e[1]
        self.count(f"plan_age.{self.last_age}")
        return e[0].copy()

    def after(self, k: int) -> None:
        """Once step k is answered: ask for the next plan if one is due."""
        if not self.sync:
            self.maybe_request(k)

    def observe_ahead(self, k: int, v: np.ndarray, u: np.ndarray) -> list[Plan]:
        """With the executor next to the plant: observe step k, return the plans to publish now.

        Nothing is answered here; the plant applies the published plans under
        the same swap rule as install(), so the schedule held here is what the
        plant applies, provided a plan arrives before its first step is taken:
        a plan for a step within `transit` of the latest observation counts as
        late already.  Where the plant's executor did otherwise (a plan lost
        or late after all), the observations leave the predicted path and the
        deviation triggers a new plan.
        """
        self.observe(k, v, u)
        # the steps the plant may have taken before a plan sent now arrives; none while it waits for the first
        self.answered = k - 1 if self.start_on_plan and not self.installed else k + self.transit
        done = self.collect()
        e = self.schedule.get(k)  # what the plant's executor applies at k, as far as this side knows
        if e is None:
            self.last_age = None
            self.count("unplanned")
        else:
            self.last_age = k - e[1]
            self.count(f"plan_age.{self.last_age}")
        self.maybe_request(k)
        return done

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        cur = self.answer(k, v, u)
        self.after(k)
        return cur

    def close(self) -> None:
        self.planner.close()
