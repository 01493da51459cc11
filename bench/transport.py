"""Benchmark 3: transport overhead. One-way latency through the real middleman at zero added
delay against a direct Zenoh publisher-subscriber pair, measured in the same run.

    python bench/transport.py [--seconds 10] [--rate-hz 1000]

Three processes, as in a run: the middleman (`python -m netem`, wall clock, a 0-delay channel),
a sender standing in for the master and a receiver standing in for the slave, both clients of
the middleman's hub session. Every period the sender publishes one wire sample on `m2s/tx`
(decoded, decided and released by the middleman onto `m2s/rx`) and one payload of the same size
on a plain key that the hub routes without Python (the direct pair); the order alternates each
period. The direct pair uses sessions (TCP links) of its own in both processes, so that neither
stream queues behind the other on a link. The receiver timestamps both at its subscriber
callback (the same kind of callback for both). Latency = arrival - publish on the host's shared
monotonic clock.

Goal: the middleman path adds <= 0.15 ms median and <= 0.5 ms p99 over the direct pair.
The middleman's own release lateness (actual - scheduled) comes from its final netstats.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from bench._common import ROOT, SCENARIOS, goal, print_machine, q, save_json, table  # noqa: E402

SIZE = 0  # filled with the encoded sample's size, so both streams carry the same bytes


def _direct_key(run: str) -> str:
    return f"bench/{run}/direct"


def _wait_start(ses, keys, run, token, role, stop_after_s=30.0):  # type: ignore[no-untyped-def]
    from teleop.net import link, wire

    hello = link.Publisher(ses, keys.hello(role), priority=link.PRIORITY_CONTROL)
    box = link.Mailbox(ses, keys.start)
    msg = wire.encode_hello(run=run, token=token, role=role, pid=os.getpid(),
                            host=socket.gethostname())
    try:
        deadline = time.monotonic() + stop_after_s
        while time.monotonic() < deadline:
            hello.put(msg)
            if box.wait(0.05):
                for raw in box.drain():
                    m = wire.decode_control(raw, run=run, token=token)
                    if isinstance(m, wire.Start):
                        return m
        raise TimeoutError("no start")
    finally:
        box.close()
        hello.close()


def receiver(a: argparse.Namespace) -> int:
    """The slave stand-in: timestamps every arrival on m2s/rx and on the direct key."""
    import zenoh

    from teleop.net import link, samples

    keys = link.Keys(a.run_id)
    token = Path(a.token_file).read_text().strip()
    arrivals: dict[str, list[tuple[int, int]]] = {"netem": [], "direct": []}
    lock = threading.Lock()

    def on_netem(sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        raw = sample.payload.to_bytes()
        d = samples.decode_delivers(raw, run=a.run_id, token=token, n=None, src="master")
        if isinstance(d, samples.DeliverColumns):
            with lock:
                arrivals["netem"].extend((seq, t) for seq, ok in zip(d.seq, d.ok, strict=True)
                                         if ok)

    def on_direct(sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        raw = sample.payload.to_bytes()
        with lock:
            arrivals["direct"].append((int.from_bytes(raw[:8], "little"), t))

    # the direct pair on sessions of its own: its own TCP links, so that neither stream waits
    # behind the other's messages on one link
    with link.open_session([], [a.connect], mode="client") as ses, \
            link.open_session([], [a.connect], mode="client") as ses_direct:
        tok = link.Token(ses, keys.alive("slave"))
        subs = [ses.declare_subscriber(keys.rx("master_to_slave"), on_netem),
                ses_direct.declare_subscriber(_direct_key(a.run_id), on_direct)]
        try:
            _wait_start(ses, keys, a.run_id, token, "slave")
            done = Path(a.out + ".done")
            while not done.exists():
                time.sleep(0.05)
            time.sleep(0.2)  # the last messages in flight
        finally:
            for s in subs:
                s.undeclare()
            tok.close()
    Path(a.out).write_text(json.dumps(arrivals))
    return 0


def sender(ses, ses_direct, a: argparse.Namespace,  # type: ignore[no-untyped-def]
           run_id: str, token: str, n_msgs: int, out: str) -> dict[str, list[int]]:
    """The master stand-in (in this process): one sample through the middleman and one direct
    payload per period, alternating which goes first."""
    from teleop.net import link, samples, wire
    from teleop.site.clock import Pacer

    keys = link.Keys(run_id)
    sent: dict[str, list[int]] = {"netem": [0] * n_msgs, "direct": [0] * n_msgs}
    tok = link.Token(ses, keys.alive("master"))
    tx = link.Publisher(ses, keys.tx("master_to_slave"))
    direct = link.Publisher(ses_direct, _direct_key(run_id))
    stopper = link.Publisher(ses, keys.stop, priority=link.PRIORITY_CONTROL)
    try:
        start = _wait_start(ses, keys, run_id, token, "master")
        tx.wait_matching(5.0)
        direct.wait_matching(5.0)
        t0 = start.t0_ns
        pacer = Pacer(max(t0, time.monotonic_ns()) + int(0.2e9), 1.0 / a.rate_hz)
        qv = np.zeros(2)
        pad = b""
        for k in range(n_msgs):
            pacer.wait(k)
            for which in (("netem", "direct") if k % 2 == 0 else ("direct", "netem")):
                if which == "netem":
                    now = time.monotonic_ns()
                    msg = samples.encode_samples(run=run_id, token=token, src="master",
                                                 seq0=k, t=[(now - t0) / 1e9], q=qv, qd=qv)
                    if not pad:
                        pad = bytes(max(0, len(msg) - 8))
                    sent["netem"][k] = time.monotonic_ns()
                    tx.put(msg)
                else:
                    payload = k.to_bytes(8, "little") + pad
                    sent["direct"][k] = time.monotonic_ns()
                    direct.put(payload)
        time.sleep(0.3)
        stopper.put(wire.encode_stop(run=run_id, token=token, reason="bench done"))
        Path(out + ".done").write_text("")
    finally:
        stopper.close()
        direct.close()
        tx.close()
        tok.close()
    return sent


def latencies(sent: dict[str, list[int]], arrivals: dict[str, list[list[int]]],
              skip: int) -> dict[str, np.ndarray]:
    out = {}
    for kind in ("netem", "direct"):
        arr = {}
        for seq, t in arrivals[kind]:
            arr.setdefault(int(seq), int(t))  # first copy
        lat = [(arr[k] - sent[kind][k]) / 1e3 for k in range(skip, len(sent[kind]))
               if k in arr and sent[kind][k]]
        out[kind] = np.asarray(lat, float)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--spin-us", type=float, default=None,
                    help="the middleman's --spin-us (default: its own default)")
    ap.add_argument("--json", help="write the raw figures here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--run-id", help=argparse.SUPPRESS)
    ap.add_argument("--token-file", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "receiver":
        return receiver(a)

    from teleop.lifecycle import wait_ready_file
    from teleop.net import link, wire
    from teleop.net.link import free_port

    print_machine("transport overhead: middleman (0 added delay) vs a direct Zenoh pair")
    run_id = f"t{int(time.time())}-{secrets.token_hex(3)}"
    token = secrets.token_hex(16)
    work = Path(tempfile.mkdtemp(prefix="bench-transport-"))
    tok = work / "token"
    tok.write_text(token)
    listen = f"tcp/127.0.0.1:{free_port()}"
    scen = SCENARIOS / "planar2_const0.toml"
    n_msgs = int(a.seconds * a.rate_hz)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    mm_cmd = [sys.executable, "-m", "netem", str(scen), "--clock", "wall", "--duration",
              str(a.seconds + 5.0), "--listen", listen, "--run-id", run_id, "--token-file",
              str(tok), "--ready-file", str(work / "netem.ready"), "-v"]
    if a.spin_us is not None:
        mm_cmd += ["--spin-us", str(a.spin_us)]
    mm_log = (work / "netem.log").open("wb")
    mm = subprocess.Popen(mm_cmd, cwd=ROOT, env=env, stdout=mm_log, stderr=subprocess.STDOUT)
    procs = [mm]
    stats: dict[str, dict] = {}  # type: ignore[type-arg]
    try:
        wait_ready_file(work / "netem.ready", 60.0, alive=mm)
        out = str(work / "arrivals.json")
        rx = subprocess.Popen([sys.executable, __file__, "--role", "receiver", "--connect", listen,
                               "--run-id", run_id, "--token-file", str(tok), "--out", out],
                              cwd=ROOT, env=env)
        procs.append(rx)
        with link.open_session([], [listen], mode="client") as ses, \
                link.open_session([], [listen], mode="client") as ses_direct:
            boxes = [link.Mailbox(ses, link.Keys(run_id).net(d), maxlen=None)
                     for d in ("master_to_slave", "slave_to_master")]
            try:
                cpu0 = time.process_time()
                sent = sender(ses, ses_direct, a, run_id, token, n_msgs, out)
                sender_cpu = time.process_time() - cpu0
                rx.wait(30)
                mm.wait(30)
                t_end = time.monotonic() + 3.0
                while len(stats) < 2 and time.monotonic() < t_end:
                    for b in boxes:
                        for raw in b.drain():
                            m = wire.decode_control(raw, run=run_id, token=token)
                            if isinstance(m, wire.NetStats):
                                stats[m.direction] = m.stats
                    time.sleep(0.05)
            finally:
                for b in boxes:
                    b.close()
        arrivals = json.loads(Path(out).read_text())
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(5)
        mm_log.close()
    skip = int(0.5 * a.rate_hz)  # the first half second: connections warming up
    lat = latencies(sent, arrivals, skip)
    rows = []
    for kind, name in (("direct", "direct Zenoh pair (hub routes, no Python)"),
                       ("netem", "through the middleman (0 added delay)")):
        x = lat[kind]
        rows.append([name, len(x), f"{q(x, 50):.0f}", f"{q(x, 99):.0f}", f"{q(x, 99.9):.0f}",
                     f"{x.max():.0f}" if len(x) else "-"])
    d50 = q(lat["netem"], 50) - q(lat["direct"], 50)
    d99 = q(lat["netem"], 99) - q(lat["direct"], 99)
    r50 = q(lat["netem"], 50) / q(lat["direct"], 50)
    r99 = q(lat["netem"], 99) / q(lat["direct"], 99)
    rows.append(["difference (middleman - direct)", "", f"{d50:+.0f}", f"{d99:+.0f}",
                 f"{q(lat['netem'], 99.9) - q(lat['direct'], 99.9):+.0f}", ""])
    rows.append(["ratio (middleman / direct)", "", f"{r50:.2f}", f"{r99:.2f}", "", ""])
    print(f"\n{a.seconds:g} s at {a.rate_hz:g} Hz, one-way latency in us "
          f"(first {skip} messages skipped)")
    print(table(["path", "n", "p50", "p99", "p99.9", "max"], rows))
    m2s = stats.get("master_to_slave", {})
    lat_s = m2s.get("lateness_s") or {}
    own = m2s.get("release_jitter_s") or {}
    cpu = m2s.get("cpu_s")
    print(f"\nmiddleman: release lateness (actual - scheduled) p50 "
          f"{(lat_s.get('p50') or float('nan')) * 1e6:.0f} us, p99 "
          f"{(lat_s.get('p99') or float('nan')) * 1e6:.0f} us; own share p50 "
          f"{(own.get('p50') or float('nan')) * 1e6:.0f} us p99 "
          f"{(own.get('p99') or float('nan')) * 1e6:.0f} us; late on arrival "
          f"{m2s.get('late_on_arrival')}; CPU "
          + (f"{cpu:.2f} s ({cpu / a.seconds * 100:.0f}% of a core)" if cpu is not None
             else "- (not reported)")
          + f"; sender CPU {sender_cpu / a.seconds * 100:.0f}% of a core")
    ok50, ok99 = d50 <= 150.0, d99 <= 500.0
    print(f"goal: +median <= 150 us: {goal(ok50)} ({d50:+.0f}); +p99 <= 500 us: {goal(ok99)} "
          f"({d99:+.0f})")
    save_json(a.json, {"latency_us": {k: v.tolist() for k, v in lat.items()},
                       "netstats": stats, "d50_us": d50, "d99_us": d99})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
