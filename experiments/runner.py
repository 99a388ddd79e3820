"""Run sweeps: resumable (skips run keys complete in the results store), `jobs` runs at a time,
each run a subprocess (`adaptslam run` for in-process/no-edge runs, `scripts/run-trace.sh` for
the compose testbed), a per-run timeout, evaluation into the store under the run key, failures
stored as `incomplete` with their error (never dropped), a rich progress bar with ETA.

Run folders: <results>/sweeps/<run key>/ (config.yaml, device out files, stdout/stderr logs,
report.md, metrics.json).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from adaptslam.paths import PROJECT_ROOT, atomic_write_text, cache_root
from evaluation.metrics import uplink_counters
from experiments.snapshot import CODE_REV_ENV, code_revision
from experiments.sweeps import UNLIMITED_MBPS, RunSpec

DEFAULT_TIMEOUT_S = 3600.0
RUN_TRACE_SCRIPT = PROJECT_ROOT / "scripts" / "run-trace.sh"
_EVAL_LOCK = threading.Lock()       # matplotlib/pyplot is not thread-safe: evaluate one at a time


class SweepUnavailableError(RuntimeError):
    """A sweep cannot run on this machine (e.g. fig6 without Docker/compose); says why."""


@dataclass
class RunOutcome:
    """What happened to one spec."""

    spec: RunSpec
    status: str                     # complete | incomplete | skipped
    seconds: float = 0.0
    error: str | None = None
    ate_rmse: float | None = None
    run_dir: Path | None = None


@dataclass
class SweepSummary:
    """Counts and timings of one `run_sweep` call."""

    planned: int = 0
    skipped: int = 0
    outcomes: list[RunOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def completed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status == "complete"]

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status != "complete"]


# ------------------------------------------------------------------ specs → configs ------
def constant_trace(mbps: float) -> Path:
    """A constant-capacity CSV trace (t_s,mbps; one interval, looped by the link) in the cache."""
    p = cache_root() / "traces" / f"const-{mbps:g}mbps.csv"
    if not p.is_file():
        atomic_write_text(p, f"t_s,mbps\n0,{mbps:g}\n")
    return p


def spec_overrides(spec: RunSpec) -> list[str]:
    """`section.field=value` config overrides realising `spec` (adaptslam.config)."""
    c = spec.constraint
    edge = "inproc" if spec.edge == "compose" else spec.edge
    ov = [f"run.sequence={spec.sequence}", f"run.mode={spec.mode}",
          f"run.policy={spec.local_policy}", f"run.edge={edge}", f"run.seed={spec.seed}",
          f"selection.seed={spec.seed}", f"upload.policy={spec.upload_policy}",
          f"link.share={spec.share}"]
    if spec.edge != "compose":
        # the ORB + stereo front end is a pure function of the images: computed once per
        # sequence and read back by every other run (device/frontend_cache.py)
        ov.append("run.frontend_cache=true")
    if spec.max_frames is not None:
        ov.append(f"run.max_frames={spec.max_frames}")
    if spec.realtime:
        ov.append("run.realtime=true")
    if spec.time_scale != 1.0:
        ov.append(f"link.time_scale={spec.time_scale}")
    if spec.l_loc is not None:
        suffix = "stereo" if spec.mode == "stereo" else "inertial"
        ov += [f"selection.l_loc_{suffix}={spec.l_loc}", f"selection.l_f_{suffix}={spec.l_f}"]
    if c.kind == "trace":
        trace = str(c.trace)
    elif c.kind == "bandwidth":
        trace = str(constant_trace(float(c.value or 0.0)))
    else:
        trace = str(constant_trace(UNLIMITED_MBPS))
    ov += [f"link.up_trace={trace}", f"link.down_trace={trace}"]
    if c.kind == "fraction":
        ov.append(f"upload.kf_fraction={c.value}")
    return ov + list(spec.overrides)


def spec_config(spec: RunSpec) -> dict[str, Any]:
    """The validated config of `spec` as a nested dict (ConfigError names a missing field)."""
    from adaptslam.config import config_from_dict

    return config_from_dict({}, spec_overrides(spec)).to_dict()


def run_id(spec: RunSpec) -> str:
    """Store row and run folder of `spec` at the code now running: its key, and from a
    snapshot (ADAPTSLAM_CODE_REV set) `<key>-<rev12>`, so one store holds several revisions'
    trials side by side (imported archives too) and a sweep resumes only its own revision's."""
    rev = os.environ.get(CODE_REV_ENV)
    return f"{spec.key}-{rev[:12]}" if rev else spec.key


def store_meta(spec: RunSpec, sweep: str | None = None) -> dict[str, Any]:
    """Results-store run row fields for `spec` (columns + extra_json keys)."""
    rev = code_revision()
    return {"run_id": run_id(spec), "key": spec.key, "sequence": spec.sequence,
            "policy": spec.policy,
            "mode": spec.mode, "trace": spec.trace_name, "seed": spec.seed,
            "spec": spec.spec_dict(), "cell_key": spec.cell_key, "sweep": sweep or spec.sweep,
            "git_rev": rev, "code_rev": rev}


# ------------------------------------------------------------------ planning ------------
def completed_keys(store: Any, keys: Sequence[str] | None = None) -> set[str]:
    """Run keys already `complete` in the results store (evaluation.store.ResultsStore)."""
    rows = store.runs(list(keys), status="complete") if keys else store.runs(status="complete")
    return {r["run_id"] for r in rows}


def plan(specs: Sequence[RunSpec], store: Any, max_runs: int | None = None
         ) -> tuple[list[RunSpec], list[RunSpec]]:
    """(to run, already complete). `max_runs` caps the runs to do (after skipping)."""
    done = set()
    ids = [run_id(s) for s in specs]
    for i in range(0, len(ids), 500):           # SQLite variable limit
        done |= completed_keys(store, ids[i:i + 500])
    todo = [s for s, i in zip(specs, ids, strict=True) if i not in done]
    skip = [s for s, i in zip(specs, ids, strict=True) if i in done]
    if max_runs is not None:
        todo = todo[:max(0, max_runs)]
    return todo, skip


# ------------------------------------------------------------------ execution -----------
def device_command(spec: RunSpec, cfg_path: Path, out_dir: Path) -> list[str]:
    """`adaptslam run` for one spec (the config file carries every setting)."""
    return [sys.executable, "-m", "adaptslam.cli", "run", "--config", str(cfg_path),
            "--out", str(out_dir)]


def compose_available() -> str | None:
    """None if the compose testbed can run here, else the reason it cannot."""
    if not RUN_TRACE_SCRIPT.is_file():
        return f"{RUN_TRACE_SCRIPT.relative_to(PROJECT_ROOT)} is missing (containers not built)"
    if shutil.which("docker") is None:
        return "the docker command is not installed"
    try:
        r = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError) as e:
        return f"docker info failed: {e}"
    if r.returncode != 0:
        return f"the Docker engine is not reachable: {r.stderr.strip()[:200]}"
    return None


def compose_command(spec: RunSpec, out_dir: Path, timeout_s: float = DEFAULT_TIMEOUT_S
                    ) -> tuple[list[str], dict[str, str]]:
    """`scripts/run-trace.sh TRACE SEQUENCE POLICY MODE` (as `make run-trace` calls it) with
    RUN_ID = run_id(spec), LINK_SCALE = share, TIME_SCALE, RUN_TIMEOUT_S, SEED and DEVICE_SETS
    (the spec's config overrides, one per line) in its environment (also OUT_DIR MAX_FRAMES
    for scripts that read them). Output: <results>/<run id>/."""
    env = dict(os.environ, TRACE=str(spec.constraint.trace), SEQUENCE=spec.sequence,
               POLICY=spec.policy, MODE=spec.mode, SEED=str(spec.seed), RUN_ID=run_id(spec),
               OUT_DIR=str(out_dir), SHARE=str(spec.share), LINK_SCALE=str(spec.share),
               TIME_SCALE=str(spec.time_scale), RUN_TIMEOUT_S=str(int(timeout_s)))
    if spec.max_frames is not None:
        env["MAX_FRAMES"] = str(spec.max_frames)
    env["DEVICE_SETS"] = "\n".join(spec.overrides)    # → the device's --set-file
    # this interpreter's venv: a sweep running from a snapshot (no .venv of its own) must
    # still find the tools and the pip that builds the app image
    bin_dir = Path(sys.executable).parent
    env.setdefault("ADAPTSLAM_BIN", str(bin_dir))
    env.setdefault("HOST_PIP", str(bin_dir / "pip"))
    return ["bash", str(RUN_TRACE_SCRIPT), str(spec.constraint.trace), spec.sequence,
            spec.policy, spec.mode], env


def compose_output(spec: RunSpec, run_dir: Path) -> Path | None:
    """The device out dir a compose run left: $OUT_DIR, else <results>/<run id>[/device]."""
    from adaptslam.paths import results_root

    for d in (run_dir / "device", results_root() / run_id(spec) / "device",
              results_root() / run_id(spec)):
        if (d / "trajectory.txt").is_file() or (d / "summary.json").is_file():
            return d
    return None


def run_subprocess(cmd: list[str], log_dir: Path, timeout_s: float,
                   env: dict[str, str] | None = None) -> tuple[int | None, str, float | None]:
    """Run `cmd` in its own process group, stdout/stderr to log_dir; kill the group on timeout.
    Returns (exit code or None on timeout, last stderr lines, CPU seconds user+sys of the
    child and its reaped descendants — os.wait4 — or None)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    cpu: float | None = None
    with open(log_dir / "stdout.log", "wb") as out, open(log_dir / "stderr.log", "wb") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=PROJECT_ROOT, env=env,
                                start_new_session=True)
        deadline = time.monotonic() + timeout_s
        rc: int | None = None
        try:
            while True:
                pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
                if pid == proc.pid:
                    rc = os.waitstatus_to_exitcode(status)
                    proc.returncode = rc
                    cpu = ru.ru_utime + ru.ru_stime
                    break
                if time.monotonic() > deadline:
                    _kill_group(proc)
                    break
                time.sleep(0.2)
        except BaseException:
            _kill_group(proc)
            raise
    tail = (log_dir / "stderr.log").read_text(errors="replace").strip().splitlines()[-8:]
    return rc, "\n".join(tail), cpu


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


def record_failure(db: Path, spec: RunSpec, error: str, run_dir: Path | None,
                   seconds: float, config: dict[str, Any] | None = None) -> None:
    """Store `spec` as an incomplete run with its error."""
    from evaluation.store import ResultsStore

    meta = store_meta(spec)
    meta.update(status="incomplete", error=error, seconds=seconds, config=config or {},
                run_dir=str(run_dir) if run_dir else None)
    with _EVAL_LOCK, ResultsStore(db) as st:
        st.add_run(meta)


def evaluate_run(db: Path, spec: RunSpec, run_dir: Path, seconds: float,
                 device_dir: Path | None = None, config: dict[str, Any] | None = None,
                 cpu_s: float | None = None) -> tuple[str, float | None, str | None]:
    """Evaluate the device out dir into the store under run_id(spec). Returns (status, ATE, error):
    a run is complete only with a finite RMS ATE."""
    from evaluation.report import write_run_report
    from evaluation.store import ResultsStore
    from experiments.global_map_eval import ensure_global_map

    src = device_dir or run_dir
    if spec.edge != "none":      # zenoh/compose: the edge's map from its store (Fig. 4)
        ensure_global_map(src, spec.sequence, spec.mode, (run_dir, src.parent))
    with _EVAL_LOCK:
        rid = run_id(spec)
        res = write_run_report(device_dir or run_dir, out_dir=run_dir, db=db, run_id=rid,
                               rrd=False)
        ate = res["metrics"].get("ate_rmse", (None, ""))[0]
        ok = ate is not None and res["status"] == "complete"
        err = None if ok else ("; ".join(res.get("notes") or [])
                               or f"device status {res['status']}")
        # write_run_report stores only its own columns: re-add the row with the spec fields
        with ResultsStore(db) as st:
            row, mets = st.get_run(rid), st.metrics(rid)
            mets.update(summary_metrics(device_dir or run_dir))
            mets["run_wall_s"] = (seconds, "s")
            mets["run_cpu_s"] = (cpu_s, "s")
            meta = {**row["extra"], **store_meta(spec), "config": row["config"] or config or {},
                    "run_dir": row["run_dir"], "scale": row["scale"], "seconds": seconds,
                    "cpu_s": cpu_s,
                    "status": "complete" if ok else "incomplete"}
            if err:
                meta["error"] = err
            st.add_run(meta)
            st.add_metrics(rid, mets)
    return ("complete", float(ate), None) if ok else ("incomplete", None, err)


def summary_metrics(device_dir: Path) -> dict[str, tuple[float | None, str]]:
    """Metrics from the device's summary.json (present with or without telemetry.jsonl):
    local_map_latency_ms = mean local-map selection + mean local BA per keyframe (Table I),
    the run's tracking/keyframe/speed counters, the share of local BAs without a fixed
    keyframe and how far edge merges moved the newest keyframe (summary.map_merges.*)."""
    import json

    p = device_dir / "summary.json"
    if not p.is_file():
        return {}
    try:
        s = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    out: dict[str, tuple[float | None, str]] = {}
    lm = s.get("local_mapping") or {}
    sel, ba = (lm.get("selection_ms") or {}).get("mean"), (lm.get("ba_ms") or {}).get("mean")
    if sel is not None and ba is not None:
        out["local_map_latency_ms"] = (float(sel) + float(ba), "ms")
    for k, v in (("local_map_selection_ms", sel), ("local_ba_ms", ba)):
        out[f"summary.{k}"] = (None if v is None else float(v), "ms")
    for k, unit in (("tracked_ratio", ""), ("keyframes", "keyframes"), ("fps", "frames/s"),
                    ("wall_s", "s"), ("dropped", "frames"), ("lost", "frames"),
                    ("frames", "frames")):
        if isinstance(s.get(k), int | float):
            out[f"summary.{k}"] = (float(s[k]), unit)
    up = uplink_counters(s)
    if isinstance(up.get("keyframes"), int | float) and up["keyframes"]:
        out["summary.kf_uploaded_fraction"] = (float(up.get("uploaded", 0)) / up["keyframes"], "")
        out["summary.bytes_up"] = (float(up.get("sent_bytes", 0)), "B")
    for k in ("mean_local", "mean_fixed", "errors"):
        if isinstance(lm.get(k), int | float):
            out[f"summary.local_mapping.{k}"] = (float(lm[k]), "")
    n_ran = (lm.get("ba_ms") or {}).get("n")
    if isinstance(lm.get("no_fixed"), int | float) and isinstance(n_ran, int | float) and n_ran:
        out["summary.local_mapping.no_fixed_share"] = (float(lm["no_fixed"]) / n_ran, "")
    mm = s.get("map_merges") if isinstance(s.get("map_merges"), dict) else {}
    for k, unit in (("n", "merges"), ("newest_jump_max_m", "m"), ("newest_jump_sum_m", "m"),
                    ("newest_jump_max_deg", "deg")):
        if isinstance(mm.get(k), int | float):
            out[f"summary.map_merges.{k}"] = (float(mm[k]), unit)
    gm = s.get("global_map") if isinstance(s.get("global_map"), dict) else {}
    for k, unit in (("keyframes", "keyframes"), ("loops", "loops"), ("settle_s", "s")):
        if isinstance(gm.get(k), int | float):
            out[f"summary.global_map.{k}"] = (float(gm[k]), unit)
    return out


def execute(spec: RunSpec, db: Path, runs_root: Path, timeout_s: float) -> RunOutcome:
    """Run one spec end to end: config → subprocess → evaluation → store row."""
    t0 = time.monotonic()
    run_dir = runs_root / run_id(spec)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    cfg: dict[str, Any] | None = None
    try:
        cfg = spec_config(spec)
        atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=True))
        atomic_write_text(run_dir / "spec.yaml", yaml.safe_dump(
            {"key": spec.key, "sweep": spec.sweep, **spec.spec_dict()}, sort_keys=True))
        if spec.edge == "compose":
            cmd, env = compose_command(spec, run_dir / "device", timeout_s)
        else:
            cmd, env = device_command(spec, run_dir / "config.yaml", run_dir / "device"), None
        rc, tail, cpu_s = run_subprocess(cmd, run_dir, timeout_s, env)
        secs = time.monotonic() - t0
        if rc is None:
            err = f"timed out after {timeout_s:.0f} s"
        elif rc != 0:
            err = f"exit code {rc}: {tail[-600:]}"
        else:
            err = None
        if err is not None:
            record_failure(db, spec, err, run_dir, secs, cfg)
            return RunOutcome(spec, "incomplete", secs, err, None, run_dir)
        device_dir = run_dir / "device"
        if spec.edge == "compose":
            found = compose_output(spec, run_dir)
            if found is None:
                err = (f"{RUN_TRACE_SCRIPT.name} exited 0 but left no trajectory.txt/"
                       f"summary.json in {device_dir} or <results>/{run_id(spec)}")
                record_failure(db, spec, err, run_dir, secs, cfg)
                return RunOutcome(spec, "incomplete", secs, err, None, run_dir)
            device_dir = found
        status, ate, err = evaluate_run(db, spec, run_dir, secs, device_dir, cfg, cpu_s)
        return RunOutcome(spec, status, time.monotonic() - t0, err, ate, run_dir)
    except Exception as e:  # any failure is recorded, never dropped
        secs = time.monotonic() - t0
        err = f"{type(e).__name__}: {e}"
        record_failure(db, spec, err, run_dir, secs, cfg)
        return RunOutcome(spec, "incomplete", secs, err, None, run_dir)


def run_specs(specs: Sequence[RunSpec], db: Path, runs_root: Path, *, jobs: int = 1,
              timeout_s: float = DEFAULT_TIMEOUT_S, max_runs: int | None = None,
              progress: bool = True, executor: Callable[..., RunOutcome] = execute
              ) -> SweepSummary:
    """Run every spec not yet complete in the store at `db`, `jobs` at a time."""
    from evaluation.store import ResultsStore

    t0 = time.monotonic()
    if any(s.edge == "compose" for s in specs):
        why = compose_available()
        if why:
            raise SweepUnavailableError(f"the compose testbed cannot run: {why}; build it with "
                                   "`make images` (issue 8) or run the in-process sweeps")
    with ResultsStore(db) as st:
        todo, skip = plan(specs, st, max_runs)
    summary = SweepSummary(planned=len(specs), skipped=len(skip))
    if not todo:
        summary.seconds = time.monotonic() - t0
        return summary
    fill_frontends(todo, jobs, progress)
    from slam.selection import kernels

    kernels.warm_up()                  # compile once here, not in every run's first keyframe
    bar = _Progress(len(todo), progress)
    with bar, ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futs = {pool.submit(executor, s, db, runs_root, timeout_s): s for s in todo}
        try:
            for f in as_completed(futs):
                o = f.result()
                summary.outcomes.append(o)
                bar.advance(o)
        except KeyboardInterrupt:
            for f in futs:
                f.cancel()
            raise
    summary.seconds = time.monotonic() - t0
    return summary


def fill_frontends(specs: Sequence[RunSpec], jobs: int, progress: bool) -> None:
    """Fill the front-end cache of every sequence a paced in-process run will read, before
    the runs start (device.frontend_fill: a paced run computing ORB itself drops frames).
    A sequence that cannot be loaded is left to its runs, which record the error."""
    from adaptslam.config import Config
    from adaptslam.paths import DataNotFoundError
    from device.frontend_fill import fill_frontend_cache

    n_features = Config().run.n_features
    frames: dict[str, int | None] = {}
    for s in specs:
        if s.edge != "compose" and s.realtime:
            prev = frames.get(s.sequence, 0)
            frames[s.sequence] = None if prev is None or s.max_frames is None \
                else max(prev, s.max_frames)
    for name, n in sorted(frames.items()):
        try:
            info = fill_frontend_cache(name, n_features, jobs=max(1, jobs), progress=progress,
                                       max_frames=n)
        except (DataNotFoundError, ValueError) as e:
            print(f"sweep: front end of {name} not prefilled: {e}", flush=True)
            continue
        if info["filled"] or info["bad"]:
            print(f"sweep: front end of {name}: {info['filled']} frames cached in "
                  f"{info['seconds']:.0f} s ({info['bad']} unreadable)", flush=True)


class _Progress:
    """rich progress bar with ETA (plain lines when disabled or not a terminal)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.done, self.failed = total, enabled, 0, 0
        self._p: Any = None

    def __enter__(self) -> _Progress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                               TextColumn("ETA"), TimeRemainingColumn(),
                               console=Console(width=None if sys.stdout.isatty() else 200))
            self._p.start()
            self._task = self._p.add_task("sweep", total=self.total, info="")
        return self

    def advance(self, o: RunOutcome) -> None:
        self.done += 1
        self.failed += o.status != "complete"
        ate = f"ATE {o.ate_rmse:.3f} m" if o.ate_rmse is not None else f"FAILED: {o.error}"
        line = f"[{self.done}/{self.total}] {o.spec.describe()} {o.seconds:.0f} s {ate}"
        if self._p is not None:
            self._p.console.print(line[:300], markup=False, highlight=False)
            self._p.update(self._task, advance=1, info=f"{self.failed} failed")
        else:
            print(line[:300], flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._p is not None:
            self._p.stop()
