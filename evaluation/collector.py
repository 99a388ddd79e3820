"""Telemetry collector: a Zenoh subscriber on the management network (never the shaped path).

Subscribes to `telemetry/**`, decodes every sample with `wire.schemas.decode_telemetry`,
counts and logs malformed ones (never raises from the callback), buffers records, and when a
device reports "run" {event: end} evaluates that run (in the caller's thread, not Zenoh's):
`results/<run-id>/` gets telemetry.jsonl, summary.json, report.md, PNGs, metrics.json and
run.rrd, and the results store gets the run + metric rows.

Records of a device's run, from its "run" start (or collector start) to its end: its own
device records, and edge/netem records naming it (payload "device", else device_id) or
coming from a shared sender id (e.g. the edge's "edge").
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

from adaptslam.paths import atomic_write_text
from evaluation.metrics import MalformedLog, write_jsonl

log = logging.getLogger(__name__)
PROGRESS_LOG_S = 30.0                     # wait_runs logs a progress line this often


class Collector:
    """Collect telemetry from `session` (a zenoh.Session) into runs under `out_root`."""

    def __init__(self, session: Any, out_root: Path, db: Path | None = None,
                 key: str = "telemetry/**", rrd: bool = True, live: Any = None) -> None:
        self.session, self.out_root, self.db, self.key = session, Path(out_root), db, key
        self.rrd = rrd
        self.live = live                         # optional RunRecorder streaming to a viewer
        self.malformed = MalformedLog()
        self.received = 0
        self.by_kind: dict[str, int] = {}
        self._records: list[Any] = []            # all valid records, arrival order
        self._start_index: dict[str, int] = {}   # device -> index of its run start
        self._start_payload: dict[str, dict[str, Any]] = {}
        self._ended: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue()
        self._lock = threading.Lock()
        self._sub: Any = None
        self.results: list[dict[str, Any]] = []
        self._last_warn = 0.0
        self._stop = threading.Event()           # request_stop(): wait_runs returns early

    def start(self) -> Collector:
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)
        return self

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception as e:  # the session may already be closing
                log.debug("undeclare failed: %s", e)
            self._sub = None

    # -- Zenoh thread -------------------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
        except Exception as e:  # never let a bad sample kill the callback
            self._bad(f"sample: unreadable ({type(e).__name__}: {e})")
            return
        self.on_bytes(key, data)

    def on_bytes(self, key: str, data: bytes) -> None:
        """Handle one message (also used by tests and replays): decode, check, buffer."""
        from wire.schemas import WireError, decode_telemetry

        self.received += 1
        try:
            rec = decode_telemetry(data)
        except WireError as e:
            self._bad(f"{key}: {e}")
            return
        except Exception as e:  # decoder bug or exotic input: count, keep going
            self._bad(f"{key}: undecodable ({type(e).__name__}: {e})")
            return
        parts = key.split("/")
        if len(parts) == 4 and (parts[1] != rec.role or parts[2] != rec.device_id
                                or parts[3] != rec.kind):
            self._bad(f"{key}: key does not match record ({rec.role}/{rec.device_id}/"
                      f"{rec.kind})")
            return
        with self._lock:
            self._records.append(rec)
            self.by_kind[rec.kind] = self.by_kind.get(rec.kind, 0) + 1
            if rec.kind == "run" and rec.role == "device":
                ev = rec.payload.get("event")
                if ev == "start":
                    self._start_index[rec.device_id] = len(self._records) - 1
                    self._start_payload[rec.device_id] = dict(rec.payload)
                elif ev == "end":
                    self._ended.put((rec.device_id, dict(rec.payload)))
            if self.live is not None:
                try:
                    self.live.log_record(rec)
                except (KeyError, TypeError, ValueError) as e:
                    self._bad(f"{key}: not drawable ({e})", count=False)

    def _bad(self, reason: str, count: bool = True) -> None:
        if count:
            self.malformed.add(reason)
        now = time.monotonic()
        if now - self._last_warn > 1.0:
            self._last_warn = now
            log.warning("malformed telemetry (%d so far): %s", self.malformed.count, reason)

    # -- caller's thread ----------------------------------------------------------------
    def records_of(self, device_id: str) -> list[Any]:
        """Snapshot of the current run's records of `device_id` (see `_belongs`)."""
        with self._lock:
            start = self._start_index.get(device_id, 0)
            recs = self._records[start:]
        devices = {r.device_id for r in recs if r.role == "device"}
        return [r for r in recs if _belongs(r, device_id, devices)]

    def finish_run(self, device_id: str, end_payload: dict[str, Any] | None = None,
                   status: str | None = None) -> dict[str, Any]:
        """Evaluate the buffered run of `device_id` into out_root/<run-id>/."""
        from evaluation.report import write_run_report
        from evaluation.store import new_run_id

        records = self.records_of(device_id)
        start = self._start_payload.get(device_id, {})
        end = end_payload or {}
        summary = {k: v for k, v in start.items() if k != "event"}
        summary.update({k: v for k, v in end.items()      # an empty end "config" keeps start's
                        if k != "event" and not (v in ({}, [], None, "") and k in summary)})
        summary["device_id"] = device_id
        if status:
            summary["status"] = status
        run_id = str(summary.get("run_id") or new_run_id(summary.get("sequence"),
                                                          summary.get("policy")))
        out = self.out_root / run_id
        out.mkdir(parents=True, exist_ok=True)
        write_jsonl(out / "telemetry.jsonl", records)
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=str))
        run_dir = out
        dev_dir = end.get("out_dir") or start.get("out_dir")
        if isinstance(dev_dir, str) and (Path(dev_dir) / "trajectory.txt").is_file():
            run_dir = Path(dev_dir)        # same filesystem: use the device's trajectory.txt
        res = write_run_report(run_dir, out_dir=out, db=self.db, records=records,
                               run_id=run_id, rrd=self.rrd, malformed=self.malformed,
                               extra_meta={k: v for k, v in summary.items()
                                           if k in ("sequence", "policy", "mode", "trace",
                                                    "scale", "seed", "config")})
        res["out_dir"] = str(out)
        res["device_id"] = device_id
        self.results.append(res)
        with self._lock:                   # forget that run; drop records nobody needs
            self._start_index.pop(device_id, None)
            self._start_payload.pop(device_id, None)
            if not self._start_index:
                self._records.clear()
        return res

    def request_stop(self) -> None:
        """Make wait_runs stop waiting (e.g. on SIGTERM): runs that started but did not end
        are evaluated as incomplete with every record received, none dropped."""
        self._stop.set()

    def progress(self) -> str:
        """One line: records received, by kind, malformed, runs started / ended."""
        with self._lock:
            kinds = " ".join(f"{k}={v}" for k, v in sorted(self.by_kind.items()))
            started = len(self._start_index)
        return (f"telemetry: {self.received} received ({kinds}), {self.malformed.count} "
                f"malformed, runs started {started}, ended {len(self.results)}")

    def wait_runs(self, n: int, timeout_s: float | None = None) -> list[dict[str, Any]]:
        """Block until `n` device runs ended (evaluating each), or the timeout passes; runs
        that started but did not end by then are evaluated as incomplete."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        done: list[dict[str, Any]] = []
        next_log = time.monotonic() + PROGRESS_LOG_S
        while len(done) < n:
            left = None if deadline is None else deadline - time.monotonic()
            if (left is not None and left <= 0) or self._stop.is_set():
                break
            if time.monotonic() >= next_log:
                next_log += PROGRESS_LOG_S
                log.info("%s", self.progress())
            try:
                dev, payload = self._ended.get(timeout=min(left, 0.5) if left else 0.5)
            except queue.Empty:
                continue
            done.append(self.finish_run(dev, payload))
        if len(done) < n:
            with self._lock:
                pending = list(self._start_index)
            for dev in pending:
                log.warning("run of %s did not end: evaluating as incomplete", dev)
                done.append(self.finish_run(dev, status="incomplete"))
        return done


def _belongs(r: Any, device_id: str, devices: set[str]) -> bool:
    """Whether record `r` is part of `device_id`'s run: device records by id; edge/netem
    records by payload "device" when present, else by id, else shared senders (an id that
    is no device's, e.g. the edge's "edge") count for every device."""
    if r.role == "device":
        return bool(r.device_id == device_id)
    owner = r.payload.get("device")
    if isinstance(owner, str):
        return owner == device_id
    return bool(r.device_id == device_id or r.device_id not in devices)
