"""Collects a run's telemetry (tele/<site>) and the middleman's records (net/<dir>) over Zenoh,
and joins master and slave by tick into the view the summary and the recording are made from."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping, Sequence
from typing import Any

from teleop.net import link, wire
from teleop.net.roles import DIRECTIONS, SITES
from teleop.observe.joiner import LiveJoiner
from teleop.observe.summary import SummaryAccumulator, build_summary
from teleop.observe.telemetry import JointView, SiteTrace, decode_tele
from teleop.observe.verdict import divergence_of
from teleop.plan import Plan


class RunObserver:
    """What an observer keeps of a run, however it was run: the sites' telemetry batches
    (recorded as they come, with the joint view as both sites' ticks arrive), their final
    reports, and the middleman's records and stats. ``Collector`` feeds it from Zenoh; the
    in-process engine (``teleop.lab.inproc``) feeds it directly, so both record and summarize
    through the same code."""

    def __init__(self, plan: Plan, recorder: Any = None, keep_rows: bool = False) -> None:
        self.plan = plan
        # the observer records (never a control loop): site batches, the joint view as both
        # sites' ticks arrive, and the middleman's per-message records
        self.rec = recorder
        # the summary is kept running as both sites' ticks arrive: the rows go to the
        # recording (if any) and are not kept, so memory does not grow with the run (issue 14);
        # `keep_rows` keeps them too, for a benchmark or a test that wants the raw telemetry
        self.joiner = LiveJoiner(plan.dt_s)
        self.acc = SummaryAccumulator(plan)
        self.keep_rows = keep_rows
        self.parts: dict[str, list[SiteTrace]] = {"master": [], "slave": []}
        self.finals: dict[str, dict[str, Any]] = {}
        self.netstats: dict[str, dict[str, Any]] = {}
        self.netrecs: dict[str, list[wire.NetRecords]] = {d: [] for d in DIRECTIONS}
        self.last_tick = {"master": -1, "slave": -1}

    def add_batch(self, site: str, batch: SiteTrace) -> None:
        if not len(batch):
            return
        if self.keep_rows:
            self.parts[site].append(batch)
        self.last_tick[site] = max(self.last_tick[site], int(batch.tick[-1]))
        if self.rec is not None:
            self.rec.log_site_batch(batch, self.plan.dt_s)
        joint = self.joiner.add(batch)
        if joint is not None:
            self.acc.add(joint)
            if self.rec is not None:
                self.rec.log_joint(joint, self.plan)

    def add_net_records(self, direction: str, m: wire.NetRecords) -> None:
        if self.keep_rows:
            self.netrecs[direction].append(m)
        if self.rec is not None:
            self.rec.log_net_records(direction, m, self.plan.dt_s)

    def view(self) -> JointView:
        """Every row received (only with ``keep_rows``)."""
        if not self.keep_rows:
            raise ValueError("the observer keeps no rows (keep_rows=False)")
        m = SiteTrace.concat(self.parts["master"])
        s = SiteTrace.concat(self.parts["slave"])
        return JointView.join(m, s, self.plan.dt_s)

    def summary(self, *, wall_time_s: float) -> dict[str, Any]:
        self.acc.missing_ticks = self.joiner.unmatched  # the ticks only one site has
        return live_summary(self.plan, self.acc, self.finals, self.netstats, wall_time_s)

    def release(self) -> None:
        """The summary's spool files (the digest's q streams past their memory share): call
        once the summary is made."""
        self.acc.close()


class Collector(RunObserver):
    """An observer of a run. It says hello (role ``observer-<name>``) until the middleman
    announces the start; a middleman started with ``--observers 1`` waits for it, so no
    telemetry is published before these subscriptions exist."""

    def __init__(self, session: Any, run_id: str, token: str, plan: Plan,
                 name: str = "launcher", recorder: Any = None, keep_rows: bool = False) -> None:
        super().__init__(plan, recorder, keep_rows)
        self.run, self.token = run_id, token
        keys = link.Keys(run_id)
        self.role = f"observer-{name}"
        self.pub_hello = link.Publisher(session, keys.hello(self.role),
                                        priority=link.PRIORITY_CONTROL)
        self.startbox = link.Mailbox(session, keys.start)
        self.started = False
        self._hello = wire.encode_hello(run=run_id, token=token, role=self.role,
                                        pid=os.getpid(), host=socket.gethostname())
        self.tele = {s: link.Mailbox(session, keys.tele(s), maxlen=None)
                     for s in SITES}
        self.net = {d: link.Mailbox(session, keys.net(d), maxlen=None) for d in DIRECTIONS}

    def poll(self) -> None:
        # both sites' batches of this poll in tick order: a backlog (an observer slower than
        # the run) drained one site after the other would leave one site's ticks far ahead in
        # the joiner, longer than it holds them
        got_batches: list[SiteTrace] = []
        for box in self.tele.values():
            for raw in box.drain():
                got = decode_tele(raw, run=self.run, token=self.token)
                if got is None:
                    continue
                site, batch, final = got
                if batch is not None and len(batch):
                    got_batches.append(batch)
                if final is not None:
                    self.finals[site] = final
        got_batches.sort(key=lambda b: int(b.tick[0]))
        for batch in got_batches:
            self.add_batch(batch.site, batch)
        for d, box in self.net.items():
            for raw in box.drain():
                m = wire.decode_control(raw, run=self.run, token=self.token)
                if isinstance(m, wire.NetStats):
                    self.netstats[m.direction] = m.stats
                elif isinstance(m, wire.NetRecords):
                    self.add_net_records(d, m)

    def greet(self) -> bool:
        """Say hello until the start is seen; True once the run has started."""
        if not self.started:
            for raw in self.startbox.drain():
                if isinstance(wire.decode_control(raw, run=self.run, token=self.token),
                              wire.Start):
                    self.started = True
            if not self.started:
                self.pub_hello.put(self._hello)
        return self.started

    def progress(self) -> int:
        self.greet()
        self.poll()
        return min(self.last_tick.values()) + 1

    def wait_final(self, timeout_s: float, need_net: bool = True) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll()
            if len(self.finals) == 2 and (not need_net or len(self.netstats) == 2):
                return True
            time.sleep(0.01)
        return False

    def summary(self, *, wall_time_s: float) -> dict[str, Any]:
        self.poll()
        return super().summary(wall_time_s=wall_time_s)

    def close(self) -> None:
        # the Zenoh side only: the summary is made after (its spool files are unlinked
        # temporary files, gone with the accumulator)
        for box in (*self.tele.values(), *self.net.values(), self.startbox):
            box.close()
        self.pub_hello.close()


def _network(direction: str, sender_final: Mapping[str, Any], receiver_final: Mapping[str, Any],
             stats: Mapping[str, Any] | None) -> dict[str, Any]:
    st = stats or {}
    rej: dict[str, int] = {}
    for src in (st.get("rejected") or {}, receiver_final.get("rejected") or {}):
        for k, v in src.items():
            rej[k] = rej.get(k, 0) + int(v)
    return {
        "sent": int(sender_final.get("ticks", 0)),
        "delivered": st.get("delivered"),
        "lost": st.get("lost"),
        "duplicated": st.get("duplicated"),
        "reordered": st.get("reordered"),
        "rejected": sum(rej.values()),
        "rejected_by_reason": rej,
        "added_delay_s": st.get("delay_s"),
        "release_lateness_s": st.get("lateness_s"),
    }


def network_of(finals: Mapping[str, Mapping[str, Any]],
               netstats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The summary's network section: what each site sent (its final report), what the
    middleman did with it, and what the receiver rejected."""
    fm, fs = finals.get("master", {}), finals.get("slave", {})
    return {
        "master_to_slave": _network("master_to_slave", fm, fs, netstats.get("master_to_slave")),
        "slave_to_master": _network("slave_to_master", fs, fm, netstats.get("slave_to_master")),
    }


#: what the summary's timing section takes from a site's final report
TIMING_KEYS = ("period_p50_s", "period_p99_s", "period_p999_s", "deadline_miss_fraction",
               "overruns", "wall_time_s", "lockstep_wait_s", "ticks", "t0_monotonic_ns",
               "clock_offset_ns", "clock_offset_uncertainty_ns")


def timing_of(finals: Mapping[str, Mapping[str, Any]], sim_s: float, wall_time_s: float,
              sites: Sequence[str] = SITES) -> dict[str, Any]:
    """The summary's timing section: the launcher's wall time and each site's own report."""
    timing: dict[str, Any] = {
        "wall_time_s": wall_time_s,
        "realtime_factor": sim_s / wall_time_s if wall_time_s > 0 else None,
    }
    for s in sites:
        f = finals.get(s, {})
        timing[s] = {k: f.get(k) for k in TIMING_KEYS}
    return timing


def live_summary(plan: Plan, view: JointView | SummaryAccumulator,
                 finals: Mapping[str, Mapping[str, Any]],
                 netstats: Mapping[str, Mapping[str, Any]], wall_time_s: float,
                 sites: Sequence[str] = SITES) -> dict[str, Any]:
    """The summary of a run from the sites' final reports and the middleman's stats."""
    safe_hold = {s: {"ticks": finals.get(s, {}).get("hold_ticks", 0),
                     "events": finals.get(s, {}).get("hold_events", [])} for s in sites}
    sites_complete = bool(finals.get("master", {}).get("complete")) and \
        bool(finals.get("slave", {}).get("complete"))
    return build_summary(plan, view, network=network_of(finals, netstats),
                         timing=timing_of(finals, _ticks(view) * plan.dt_s, wall_time_s, sites),
                         safe_hold=safe_hold, sites_complete=sites_complete,
                         divergence=divergence_of(finals))


def _ticks(view: JointView | SummaryAccumulator) -> int:
    return view.n if isinstance(view, SummaryAccumulator) else len(view.t)
