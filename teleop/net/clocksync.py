"""Clock synchronisation over Zenoh (`Keys.sync`): the middleman answers pings with its
`time.monotonic_ns()`, a site measures its offset from the exchange with the smallest round trip.

On one host every process shares `time.monotonic_ns()` (FACTS) and the offset comes out near 0;
across hosts it is what turns the middleman's start time into the site's own clock. The
uncertainty of the offset is half the best round trip.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any

from teleop.net import wire
from teleop.net.link import Keys


class SyncServer:
    """Answers clock-sync pings on `Keys.sync` with this host's `time.monotonic_ns()`."""

    def __init__(self, session: Any, keys: Keys, *, run: str, token: str) -> None:
        self._key = keys.sync
        self._run = run
        self._token = token
        self._closed = False
        self.served = 0
        self._q: Any = session.declare_queryable(keys.sync, self._on_query)

    def _on_query(self, query: Any) -> None:
        t_server = time.monotonic_ns()
        payload = query.payload
        msg = wire.decode_control(
            b"" if payload is None else payload.to_bytes(), run=self._run, token=self._token
        )
        if not isinstance(msg, wire.Ping):
            return
        with contextlib.suppress(Exception):
            query.reply(
                self._key,
                wire.encode_pong(
                    run=self._run,
                    token=self._token,
                    t_client_ns=msg.t_client_ns,
                    t_server_ns=t_server,
                ),
            )
            self.served += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._q.undeclare()


@dataclass(frozen=True)
class ClockOffset:
    """`server_ns ~= client_ns + offset_ns`, from the exchange with the smallest round trip."""

    offset_ns: int
    rtt_ns: int
    samples: int


def measure_clock_offset(
    session: Any, keys: Keys, *, run: str, token: str, n: int = 16, timeout_s: float = 1.0
) -> ClockOffset:
    """Ping the SyncServer `n` times; raise TimeoutError if no pong came back at all."""
    best: tuple[int, int] | None = None
    got = 0
    for _ in range(n):
        t1 = time.monotonic_ns()
        ping = wire.encode_ping(run=run, token=token, t_client_ns=t1)
        for reply in session.get(keys.sync, payload=ping, timeout=timeout_s):
            t2 = time.monotonic_ns()
            ok = reply.ok
            if ok is None:
                continue
            msg = wire.decode_control(ok.payload.to_bytes(), run=run, token=token)
            if not isinstance(msg, wire.Pong) or msg.t_client_ns != t1:
                continue
            got += 1
            rtt = t2 - t1
            offset = msg.t_server_ns - (t1 + t2) // 2  # the server read its clock mid-trip
            if best is None or rtt < best[0]:
                best = (rtt, offset)
    if best is None:
        raise TimeoutError(f"no clock-sync reply on {keys.sync} within {timeout_s} s")
    return ClockOffset(offset_ns=best[1], rtt_ns=best[0], samples=got)
