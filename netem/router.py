"""The netem router: trace-driven HTB shaping per direction + delay/loss + telemetry/control.

Runs in the network namespace (or container) that holds the two interfaces; it never creates
namespaces. Uplink (device → edge) is shaped on the edge-side egress, downlink on the
device-side egress. Delay/loss: the kernel `netem` qdisc as HTB leaf where it exists (path
"kernel-netem"), else the NFQUEUE stage of `netem.delay` in a child process plus iptables
random loss (path "nfqueue"). One persistent `tc -force -batch -` applies every rate change.

Per trace interval and direction it records (JSON lines in `interval_log`, and telemetry
"capacity"/"bytes" on the management Zenoh session): applied and trace capacity, bytes and
packets delivered (egress interface counters), packets dropped (qdisc), the router's CPU.
Zenoh queryables: `control/netem/capacity` → msgpack {up_bps, down_bps (raw trace capacity
before the share), share, t_s, applied_up_bps, applied_down_bps, path, running};
`control/netem/cmd` with a msgpack payload {"cmd": "start"|"stop"|"seek", "t_s": float}.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from netem import delay as nfq
from netem import tc
from netem.egress_count import EgressCounter
from netem.schedule import DirectionSchedule, RateChange, TraceClock, next_wake_wall
from traces import Trace

HEALTH_EVERY_S = 1.0


class RouterFaultError(RuntimeError):
    """The router cannot keep emulating faithfully (e.g. the delay stage died)."""


@dataclass
class RouterSettings:
    """Everything `adaptslam netem run` configures. Rates bit/s, times s, queue ms/bytes."""

    dev_if: str
    edge_if: str
    up: Trace                      # already time-scaled/offset/looped (wall seconds)
    down: Trace
    share: float = 1.0             # --link-scale
    delay_ms: float = 20.0         # one-way, each direction
    loss: float = 0.0              # random loss probability per packet, each direction
    queue_ms: float = 200.0        # droptail limit in ms at the current rate ...
    queue_bytes: int | None = None  # ... or a fixed limit in bytes
    duration_s: float | None = None
    start_paused: bool = False
    interval_log: Path | None = None
    mgmt_listen: list[str] = field(default_factory=list)
    mgmt_connect: list[str] = field(default_factory=list)
    device_id: str = "dev0"
    queue_num: int = 7100          # NFQUEUE numbers queue_num (up) and queue_num + 1 (down)
    force_path: str | None = None  # "nfqueue" to skip kernel netem even if present


@dataclass
class _Dir:
    name: str
    dev: str
    sched: DirectionSchedule
    queue_num: int = 0
    limit_bytes: int = 0
    leaf_handle: int = 10
    in_outage: bool = False
    last: tc.Counters | None = None
    last_drops: int = 0
    change: RateChange | None = None


def _softirq_s() -> float:
    """Machine-wide softirq CPU seconds (/proc/stat; includes other processes' traffic)."""
    try:
        f = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(f[7]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _cpu_s(pid: int | None = None) -> float:
    """user+system CPU seconds of this process (all threads) or of `pid`."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


class Router:
    """Set up with `start()`, run with `serve()`, always `teardown()` (see `run_router`)."""

    def __init__(self, s: RouterSettings, log: Any = None) -> None:
        self.s = s
        self.log = log or (lambda msg: print(f"netem: {msg}", file=sys.stderr, flush=True))
        self.clock = TraceClock()
        self.dirs = [
            _Dir("up", s.edge_if, DirectionSchedule("up", s.up, s.share), s.queue_num),
            _Dir("down", s.dev_if, DirectionSchedule("down", s.down, s.share), s.queue_num + 1)]
        self.path = "nfqueue"
        self.batch: tc.TcBatch | None = None
        self.stage: subprocess.Popen | None = None
        self.cmds: queue.Queue[dict[str, Any]] = queue.Queue()
        self.mgmt: Any = None   # netem.control.ManagementPlane when a mgmt endpoint is given
        self._fwd_before: dict[str, bool] = {}
        self._log_f: Any = None
        self.faults = 0
        self.tc_errors = 0
        self.records = 0
        self._sirq_prev = _softirq_s()
        self.egress: dict[str, EgressCounter] = {}   # direction -> TCP retransmission counter

    # ------------------------------------------------------------------ setup
    def start(self) -> None:
        """Check interfaces, detect the delay path, install shaping/delay/loss, telemetry."""
        s = self.s
        if os.geteuid() != 0:
            raise ValueError("netem run needs root (CAP_NET_ADMIN) for tc and iptables")
        for dev in (s.dev_if, s.edge_if):
            if not Path(f"/sys/class/net/{dev}").exists():
                raise ValueError(f"interface {dev!r} does not exist in this network namespace")
        if s.dev_if == s.edge_if:
            raise ValueError("--dev-if and --edge-if must be different interfaces")
        for dev in (s.dev_if, s.edge_if):
            tc.offloads_off(dev)
        has_netem = s.force_path != "nfqueue" and tc.kernel_has_netem(s.dev_if)
        self.path = "kernel-netem" if has_netem else "nfqueue"
        self.log(f"delay/loss path: {self.path}"
                 + ("" if has_netem else " (kernel has no netem qdisc)"))
        if s.interval_log:
            s.interval_log.parent.mkdir(parents=True, exist_ok=True)
            self._log_f = s.interval_log.open("a", buffering=1)
        self.batch = tc.TcBatch()
        self._install_shapers()
        for d in self.dirs:   # new vs retransmitted TCP payload after the shaper
            try:
                self.egress[d.name] = EgressCounter(d.dev)
            except OSError as e:
                self.log(f"no TCP egress accounting on {d.dev}: {e}")
        if self.path == "nfqueue" and (s.delay_ms > 0 or s.loss > 0):
            self._start_delay_stage()
        for dev in (s.dev_if, s.edge_if):
            self._fwd_before[dev] = tc.get_forwarding(dev)
            if not self._fwd_before[dev]:
                try:
                    tc.set_forwarding(dev, True)
                except OSError as e:
                    raise ValueError(
                        f"cannot enable IPv4 forwarding on {dev} ({e}); in a container start "
                        "it with sysctl net.ipv4.ip_forward=1 (docker --sysctl / compose "
                        "sysctls)") from None
        self._open_zenoh()
        self._emit("counter", {"name": "path", "value": self.path})
        if not s.start_paused:
            self.clock.start(time.monotonic())

    def _leaf(self) -> str | None:
        if self.path != "kernel-netem":
            return None
        # netem's limit (packets) covers its delay line AND the droptail queue
        top = max(float(d.sched.trace.bps.max()) for d in self.dirs) * self.s.share
        in_flight = top / 8.0 * self.s.delay_ms / 1000.0
        queue = self.s.queue_bytes or tc.queue_limit_bytes(top, self.s.queue_ms)
        limit_pk = max(1000, int((in_flight + queue) / tc.MTU_FRAME) + 1)
        loss = f" loss {self.s.loss * 100:.4f}%" if self.s.loss > 0 else ""
        return f"netem delay {self.s.delay_ms:.3f}ms limit {limit_pk}{loss}"

    def _normal_leaf(self, d: _Dir) -> str:
        return self._leaf() or f"bfifo limit {d.limit_bytes}"

    def _install_shapers(self) -> None:
        assert self.batch is not None
        for d in self.dirs:
            ch = d.sched.rate_at(self.clock.now(time.monotonic()))
            # starting in an outage: install at the trace's top rate; serve() applies the outage
            rate = ch.applied_bps or float(d.sched.trace.bps.max()) * self.s.share or 1e6
            d.limit_bytes = self.s.queue_bytes or tc.queue_limit_bytes(rate, self.s.queue_ms)
            d.leaf_handle, d.in_outage, d.change = 10, False, None
            lines = tc.htb_setup_cmds(d.dev, rate, d.limit_bytes, self._leaf())
            for line in lines:   # verified one by one so a bad setup fails loudly
                p = tc.run(["tc", *line.split()], check=False)
                if p.returncode != 0:
                    raise RuntimeError(f"tc {line}: {p.stderr.strip()}")
            d.last = tc.read_counters(d.dev)
            st = tc.qdisc_stats(d.dev)
            d.last_drops = st["drops"] if st else 0

    def _start_delay_stage(self) -> None:
        s = self.s
        nfq.remove_chain()
        nfq.install_chain()
        for dev in (s.edge_if, s.dev_if):
            if s.loss > 0:
                nfq.add_loss_rule(dev, s.loss)
        if s.delay_ms <= 0:
            return
        self.stage = subprocess.Popen(
            [sys.executable, "-m", "netem.delay", "--queue", f"{s.queue_num}:{s.delay_ms}",
             "--queue", f"{s.queue_num + 1}:{s.delay_ms}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.stage.stdout is not None
        line = self.stage.stdout.readline().strip()
        if line != "ready":
            err = self.stage.stderr.read() if self.stage.stderr else ""
            raise RouterFaultError(f"NFQUEUE delay stage failed to start: {line} {err.strip()}")
        nfq.add_queue_rule(s.edge_if, s.queue_num)
        nfq.add_queue_rule(s.dev_if, s.queue_num + 1)
        self.log(f"NFQUEUE delay stage pid {self.stage.pid}: {s.delay_ms} ms each way")

    # ------------------------------------------------------------------ zenoh
    def _open_zenoh(self) -> None:
        s = self.s
        if s.mgmt_listen or s.mgmt_connect:
            from netem.control import ManagementPlane

            self.mgmt = ManagementPlane(s.mgmt_listen, s.mgmt_connect, s.device_id,
                                        self.capacity_state, self.cmds.put)

    def capacity_state(self) -> dict[str, Any]:
        """What the capacity queryable answers (raw trace capacity before the share)."""
        cur = {d.name: d.change for d in self.dirs}
        return {
            "up_bps": cur["up"].trace_bps if cur["up"] else 0.0,
            "down_bps": cur["down"].trace_bps if cur["down"] else 0.0,
            "applied_up_bps": cur["up"].applied_bps if cur["up"] else 0.0,
            "applied_down_bps": cur["down"].applied_bps if cur["down"] else 0.0,
            "share": self.s.share, "t_s": self.clock.now(time.monotonic()),
            "path": self.path, "running": self.clock.running,
        }

    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        if self.mgmt is not None:
            try:
                self.mgmt.emit(kind, self.clock.now(time.monotonic()), payload)
            except Exception as e:  # telemetry must never stop the shaping
                self.faults += 1
                self.log(f"telemetry {kind} failed: {e}")

    # ------------------------------------------------------------------ main loop
    def serve(self) -> None:
        """Apply the schedule until the duration ends, stop is requested or a fault.

        The calling thread (only it: children and Zenoh threads exist already) asks for
        SCHED_FIFO priority so rate changes stay on time on a loaded machine; it sleeps
        between changes, so it cannot starve others. Falls back quietly if not permitted.
        """
        assert self.batch is not None
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        t_begin = time.monotonic()
        force, next_health = True, t_begin + HEALTH_EVERY_S
        cpu_prev, cpu_t_prev = self._cpu_total(), t_begin
        while True:
            now = time.monotonic()
            if self.s.duration_s is not None and now - t_begin >= self.s.duration_s:
                break
            tt = self.clock.now(now)
            changes = [(d, ch) for d in self.dirs if (ch := d.sched.due(tt, force)) is not None]
            force = False
            if changes:
                self._apply(changes, cpu_prev, cpu_t_prev)
                cpu_prev, cpu_t_prev = self._cpu_total(), time.monotonic()
            if now >= next_health:
                force = self._health()
                next_health = now + HEALTH_EVERY_S
            wake = next_wake_wall(self.clock, [d.sched for d in self.dirs], now, 0.5)
            wake = min(wake, next_health)
            if self.s.duration_s is not None:
                wake = min(wake, t_begin + self.s.duration_s)
            try:
                cmd = self.cmds.get(timeout=max(0.0, wake - time.monotonic()))
            except queue.Empty:
                continue
            force = self._handle(cmd) or force

    def _handle(self, cmd: dict[str, Any]) -> bool:
        now = time.monotonic()
        self.log(f"control: {cmd}")
        if cmd["cmd"] == "start":
            self.clock.start(now)
        elif cmd["cmd"] == "stop":
            self.clock.stop(now)
        elif cmd["cmd"] == "seek":
            self.clock.seek(now, float(cmd["t_s"]))
            return True
        return False

    def _apply(self, changes: list[tuple[_Dir, RateChange]], cpu_prev: float,
               cpu_t_prev: float) -> None:
        """Sample counters, change rates (one batch write), then record and publish."""
        assert self.batch is not None
        samples = [tc.read_counters(d.dev) for d, _ in changes]
        lines: list[str] = []
        releases: list[_Dir] = []
        for d, ch in changes:
            if ch.applied_bps <= 0:
                if not d.in_outage:
                    lines.append(self._enter_outage(d))
                continue
            lines.append(tc.htb_change_cmd(d.dev, ch.applied_bps))
            if self.s.queue_bytes is None and self.path == "nfqueue":
                d.limit_bytes = tc.queue_limit_bytes(ch.applied_bps, self.s.queue_ms)
            if d.in_outage:   # fresh leaf with the normal queue, then let held packets go
                d.in_outage = False
                d.leaf_handle = 30 - d.leaf_handle
                lines.append(tc.leaf_replace_cmd(d.dev, d.leaf_handle, self._normal_leaf(d)))
                releases.append(d)
            elif self.path == "nfqueue" and self.s.queue_bytes is None:
                lines.append(tc.bfifo_change_cmd(d.dev, d.limit_bytes, d.leaf_handle))
        self._send(lines)
        if releases:
            time.sleep(0.002)   # let tc apply the new leaf before the held packets arrive
            for d in releases:
                self._stage_ctl(f"release {d.queue_num}")
        cpu_now, sirq_now = self._cpu_total(), _softirq_s()
        sirq, self._sirq_prev = sirq_now - self._sirq_prev, sirq_now
        for (d, ch), c in zip(changes, samples, strict=True):
            self._record(d, c, cpu_now - cpu_prev, time.monotonic() - cpu_t_prev, sirq)
            d.change, d.last = ch, c
            self._emit("capacity", {"direction": d.name, "bps": ch.applied_bps,
                                    "trace_bps": ch.trace_bps, "share": self.s.share,
                                    "interval": ch.interval})
        errs = self.batch.take_errors()
        if errs:
            self.tc_errors += len(errs)
            self.log(f"tc: {' | '.join(errs[-3:])}")

    def _enter_outage(self, d: _Dir) -> str:
        """Outage: the stage holds arrivals; the shaper's leaf becomes a zero-length queue
        (its packets are dropped; the class keeps its rate, so no token debt)."""
        d.in_outage = True
        self._stage_ctl(f"hold {d.queue_num} {max(1, d.limit_bytes // tc.MTU_FRAME)}")
        d.leaf_handle = 30 - d.leaf_handle
        return tc.leaf_replace_cmd(d.dev, d.leaf_handle, "bfifo limit 0")

    def _stage_ctl(self, line: str) -> None:
        if self.stage is not None and self.stage.stdin is not None:
            try:
                self.stage.stdin.write(line + "\n")
                self.stage.stdin.flush()
            except OSError as e:
                raise RouterFaultError(f"NFQUEUE delay stage is gone ({e})") from None

    def _send(self, lines: list[str]) -> None:
        assert self.batch is not None
        if not lines:
            return
        try:
            self.batch.send(*lines)
        except (RuntimeError, OSError) as e:
            self.log(f"tc batch failed ({e}); restarting it")
            self.faults += 1
            self.batch = tc.TcBatch()
            self.batch.send(*lines)

    def _record(self, d: _Dir, c: tc.Counters | None, cpu_s: float, wall_s: float,
                softirq_s: float = 0.0) -> None:
        prev, ch = d.last, d.change
        if ch is None or prev is None or c is None:
            return
        st = tc.qdisc_stats(d.dev)
        drops = st["drops"] if st else d.last_drops
        window = c.t_wall - prev.t_wall
        rec = {
            "direction": d.name, "interval": ch.interval, "trace_t_start": ch.trace_s,
            "trace_t_end": ch.next_change_trace_s,
            "wall_start": prev.t_wall, "wall_end": c.t_wall, "window_s": window,
            "trace_bps": ch.trace_bps, "applied_bps": ch.applied_bps,
            "expected_bytes": ch.applied_bps * window / 8.0 if ch.trace_bps > 0 else 0.0,
            "bytes": c.tx_bytes - prev.tx_bytes, "packets": c.tx_packets - prev.tx_packets,
            "dropped_packets": max(0, drops - d.last_drops),
            "backlog_bytes": st["backlog"] if st else None,
            "cpu_cores": cpu_s / wall_s if wall_s > 0 else 0.0,   # router + delay stage
            "softirq_cores_machine": softirq_s / wall_s if wall_s > 0 else 0.0,
        }
        d.last_drops = drops
        self.records += 1
        if self._log_f is not None:
            self._log_f.write(json.dumps(rec) + "\n")
        self._emit("bytes", rec)

    def _cpu_total(self) -> float:
        return _cpu_s() + (_cpu_s(self.stage.pid) if self.stage else 0.0)

    def _health(self) -> bool:
        """Watch the stage (fatal if dead) and the interfaces (re-install if they vanished)."""
        if self.stage is not None and self.stage.poll() is not None:
            err = self.stage.stderr.read() if self.stage.stderr else ""
            raise RouterFaultError(f"NFQUEUE delay stage died (exit {self.stage.returncode}): "
                              f"{err.strip()[-500:]}")
        reinstalled = False
        for d in self.dirs:
            if not Path(f"/sys/class/net/{d.dev}").exists():
                self._fault(f"interface {d.dev} is missing")
                continue
            st = tc.qdisc_stats(d.dev)
            if st is None or st["kind"] != "htb":
                self._fault(f"shaper on {d.dev} is gone (interface re-created?); re-installing")
                try:
                    tc.offloads_off(d.dev)
                    self._install_shapers()
                    with contextlib.suppress(OSError):
                        tc.set_forwarding(d.dev, True)
                    reinstalled = True
                except RuntimeError as e:
                    self._fault(f"re-install on {d.dev} failed: {e}")
        return reinstalled

    def _fault(self, what: str) -> None:
        self.faults += 1
        self.log(what)
        self._emit("fault", {"what": what})

    # ------------------------------------------------------------------ teardown
    def teardown(self, failed: bool = False) -> None:
        """Normal end: remove the NFQUEUE rules before stopping the stage, remove the chain,
        restore forwarding. After a failure: forwarding OFF first (fail closed: no unemulated
        traffic passes); where that is impossible (read-only /proc/sys in a container) the
        NFQUEUE rules stay, and with no listener they drop everything."""
        keep_rules = False
        if failed:
            for dev in self._fwd_before:
                try:
                    tc.set_forwarding(dev, False)
                except OSError:
                    keep_rules = True
            if keep_rules:
                self.log("cannot disable forwarding: leaving the NFQUEUE rules in place "
                         "(no listener: all forwarded traffic is dropped)")
        if self.stage is not None:
            if not keep_rules:
                nfq.remove_queue_rules()
            if self.stage.poll() is None:
                self.stage.terminate()
                try:
                    out, _ = self.stage.communicate(timeout=5)
                    if out.strip():
                        self.log(f"delay stage: {out.strip().splitlines()[-1]}")
                except subprocess.TimeoutExpired:
                    self.stage.kill()
        if (self.stage is not None or self.s.loss > 0) and not keep_rules:
            nfq.remove_chain()
        if not failed:
            for dev, before in self._fwd_before.items():
                if not before:
                    with contextlib.suppress(OSError):
                        tc.set_forwarding(dev, False)
        for name, ec in self.egress.items():
            rec = {"record": "tcp_egress", "dir": name, "ifname": ec.ifname, **ec.stop()}
            self.log(f"{name}: TCP payload {rec['tcp_payload_bytes']} B, of which "
                     f"{rec['dup_payload_bytes']} B retransmitted duplicates")
            if self._log_f is not None:
                self._log_f.write(json.dumps(rec) + "\n")
        for d in self.dirs:
            tc.remove_shaper(d.dev)
        if self.batch is not None:
            self.batch.close()
        if self.mgmt is not None:
            self.faults += self.mgmt.bad_commands
            self.mgmt.close()
        if self._log_f is not None:
            self._log_f.close()


def run_router(s: RouterSettings) -> int:
    """Start, serve, tear down. 0 = normal end, 3 = fault (printed); setup problems raise
    ValueError (one line from the CLI, exit 2) after cleaning up."""
    r = Router(s)
    failed = False

    def _term(_sig: int, _frm: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        try:
            r.start()
        except (RuntimeError, OSError, subprocess.SubprocessError) as e:
            if isinstance(e, RouterFaultError):
                raise
            raise ValueError(f"router setup failed: {e}") from e
        print(json.dumps({"event": "ready", "path": r.path, "pid": os.getpid(),
                          "settings": {k: v for k, v in asdict(s).items()
                                       if k not in ("up", "down")}}, default=str), flush=True)
        r.serve()
    except RouterFaultError as e:
        failed = True
        r.log(f"FATAL: {e} — forwarding disabled, no unemulated traffic passes")
        r._emit("fault", {"what": str(e)})
        return 3
    except KeyboardInterrupt:
        pass
    finally:
        r.teardown(failed=failed)
        r.log(f"stopped: {r.records} interval records, {r.faults} faults, "
              f"{r.tc_errors} tc errors")
    return 0
