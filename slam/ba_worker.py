"""Local BA in a separate process: GTSAM holds the GIL for a whole call, so solving in a
thread of the tracking process stalls tracking; a worker process runs in parallel (as
ORB-SLAM3's LocalMapping thread does next to Tracking).

The worker is `python -m slam.ba_worker FD` (a fresh interpreter: no fork of a threaded
process, and unlike multiprocessing's spawn it never re-imports the caller's __main__),
talking over a socketpair wrapped in `multiprocessing.connection.Connection`. The client
sends a pickled ("solve", seq, `BAProblem`, evict) and receives (seq, `BASolution` or an
error string, solve ms). Preintegrations (GTSAM objects, ~8 kB pickled) are sent once per
keyframe: the client mirrors the worker's cache (kf id → preintegration) and only ships new
or changed ones, plus the ids to evict. `abort()` (from another thread) asks the worker to
stop the BA in flight after its current LM iteration (ORB-SLAM's InterruptBA when a
keyframe arrives); it carries the sequence number, so a late abort never hits the next
problem. Times: `send_ms` (pickle + write), `solve_ms` (worker wall), `rtt_ms` (send →
reply decoded); transfer overhead = rtt − solve.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from slam.local_ba import BAProblem, BASolution

log = logging.getLogger(__name__)

MAX_CACHED_PIMS = 512


@dataclass
class Transfer:
    """Timing and size of one round trip (ms, bytes)."""

    send_ms: float
    rtt_ms: float
    solve_ms: float
    bytes_out: int
    bytes_in: int
    pims_sent: int

    @property
    def overhead_ms(self) -> float:
        return self.rtt_ms - self.solve_ms


def _serve(conn: Any) -> None:
    """Worker loop: messages ("solve", seq, problem, evict) | ("abort", seq) | None (quit)."""
    from slam.local_ba import solve_problem

    conn.send_bytes(pickle.dumps(("ready",)))        # imports done: the client may go on
    cache: dict[int, Any] = {}
    quit_after = False
    while not quit_after:
        try:
            msg = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return
        if msg is None:
            return
        if msg[0] != "solve":
            continue                     # an abort for a problem already answered
        _, seq, prob, evict = msg
        for k in evict:
            cache.pop(k, None)
        cache.update(prob.pims)
        aborted = False

        def should_stop(seq: int = seq) -> bool:
            nonlocal aborted, quit_after
            while not aborted and conn.poll(0):
                m = pickle.loads(conn.recv_bytes())
                if m is None:
                    quit_after = True
                    aborted = True
                elif m[0] == "abort" and m[1] == seq:
                    aborted = True
            return aborted

        t0 = time.perf_counter()
        try:
            need = {k: cache[k] for k in _pim_ids(prob)}
            sol: Any = solve_problem(replace(prob, pims=need), should_stop)
        except Exception as e:  # reported to the client, the worker keeps serving
            sol = f"{type(e).__name__}: {e}"
        conn.send_bytes(pickle.dumps((seq, sol, (time.perf_counter() - t0) * 1e3),
                                     protocol=pickle.HIGHEST_PROTOCOL))


def _pim_ids(prob: BAProblem) -> list[int]:
    if prob.prev is None:
        return []
    return [int(k) for k, j in zip(prob.kf_ids.tolist(), prob.prev.tolist(), strict=True)
            if j >= 0]


class BAWorker:
    """Client of one local-BA worker process (see module doc). Not thread-safe: one caller."""

    def __init__(self, timeout_s: float = 120.0) -> None:
        self.timeout_s = timeout_s
        self._proc: subprocess.Popen | None = None
        self._conn: Any = None
        self._sent: dict[int, Any] = {}     # mirror of the worker's preintegration cache
        self.restarts = 0
        self._seq = 0
        self._inflight: int | None = None
        self._send_lock = threading.Lock()
        self.start()

    def start(self) -> None:
        """(Re)start the worker process; returns once it is ready to solve."""
        a, b = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        fd = b.fileno()
        self._proc = subprocess.Popen([sys.executable, "-m", "slam.ba_worker", str(fd)],
                                      pass_fds=(fd,), env=env, stdin=subprocess.DEVNULL)
        b.close()
        self._conn = Connection(a.detach())
        self._sent = {}
        # wait until the worker imported GTSAM (~0.5-1 s), so the first keyframes of a run
        # do not queue behind the interpreter start-up
        ok = False
        with contextlib.suppress(OSError, EOFError):
            ok = (self._conn.poll(self.timeout_s)
                  and pickle.loads(self._conn.recv_bytes()) == ("ready",))
        if not ok:
            self._kill()
            raise RuntimeError("local BA worker did not start")

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def solve(self, prob: BAProblem) -> tuple[BASolution, Transfer]:
        """Solve in the worker; raises RuntimeError on a worker error, timeout or death
        (the worker is restarted for the next call)."""
        if not self.alive:
            self.restarts += 1
            self.start()
        want = _pim_ids(prob)
        new = {k: prob.pims[k] for k in want if self._sent.get(k) is not prob.pims.get(k)}
        evict: list[int] = []
        if len(self._sent) + len(new) > MAX_CACHED_PIMS:
            keep = set(want)
            evict = [k for k in self._sent if k not in keep][: len(self._sent) + len(new)
                                                             - MAX_CACHED_PIMS // 2]
        t0 = time.perf_counter()
        self._seq += 1
        seq = self._seq
        data = pickle.dumps(("solve", seq, replace(prob, pims=new, T_w_c0=None), evict),
                            protocol=pickle.HIGHEST_PROTOCOL)
        try:
            with self._send_lock:
                self._conn.send_bytes(data)
                self._inflight = seq
            t1 = time.perf_counter()
            if not self._conn.poll(self.timeout_s):
                raise TimeoutError(f"local BA worker: no reply in {self.timeout_s} s")
            reply = self._conn.recv_bytes()
        except (OSError, EOFError, TimeoutError) as e:
            self._kill()
            raise RuntimeError(f"local BA worker failed: {type(e).__name__}: {e}") from e
        finally:
            self._inflight = None
        for k in evict:
            self._sent.pop(k, None)
        self._sent.update(new)
        rseq, sol, solve_ms = pickle.loads(reply)
        t2 = time.perf_counter()
        if rseq != seq:
            self._kill()
            raise RuntimeError(f"local BA worker: reply {rseq} to request {seq}")
        if isinstance(sol, str):
            raise RuntimeError(f"local BA worker: {sol}")
        return sol, Transfer((t1 - t0) * 1e3, (t2 - t0) * 1e3, solve_ms, len(data), len(reply),
                             len(new))

    def abort(self) -> bool:
        """Ask the worker to stop the BA in flight after its current LM iteration (safe to
        call from another thread; no-op when idle). True if a request was sent."""
        with self._send_lock:
            seq = self._inflight
            if seq is None or self._conn is None:
                return False
            try:
                self._conn.send_bytes(pickle.dumps(("abort", seq)))
            except (OSError, EOFError):
                return False
            return True

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        self._proc = None

    def close(self) -> None:
        """Stop the worker (graceful, then kill)."""
        if self._proc is None:
            return
        with self._send_lock, contextlib.suppress(OSError, EOFError):
            self._conn.send_bytes(pickle.dumps(None))
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(5)
        self._kill()
        self._conn.close()


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
