"""Run the containerised testbed once (compose.yaml) and verify the data path.

Called by scripts/run-trace.sh (`make run-trace`); stdlib only (runs with any python3).

  stack.py --run-id ID --trace foot3 --sequence euroc-micro --policy adaptslam --mode stereo
           [--link-scale 0.05] [--time-scale 1] [--probe] [--timeout 3600]

Image names come from the environment (ADAPTSLAM_APP_IMAGE, ADAPTSLAM_NETEM_IMAGE,
ADAPTSLAM_EVAL_IMAGE, printed by scripts/build-images.sh). It brings the stack up (evaluation
→ netem → edge → device, each waiting for the previous one's health check), streams the
device's log, records every service's health and exit code, waits for the device to finish
and for the evaluation to write its report, stops edge and netem, saves all logs, and always
removes containers and networks (`down -v`). Afterwards stack_verify.py checks the data
path from netem's interval log (netem-intervals.jsonl: egress interface counters per trace
interval): netem's TCP payload bytes device → edge vs the device's Zenoh bytes, and the
bytes delivered per trace interval vs the capacity applied in it.
Everything lands in results/<run-id>/stack.json; a failed or partial run also gets an
INCOMPLETE file naming the reason. Exit status: 0 ok, 1 run failed, 2 bad usage.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from stack_verify import headline, verify_path  # run-trace.sh calls stack.headline

PROJECT = Path(__file__).resolve().parent.parent
SERVICES = ("evaluation", "netem", "edge", "device")


def say(msg: str) -> None:
    print(f"run-trace: {msg}", flush=True)


class StackError(RuntimeError):
    """The stack could not run to the end; the message is the one line shown to the user."""


def compose_command() -> list[str]:
    """`docker compose` (v2 plugin) if present, else `docker-compose` (v1)."""
    if shutil.which("docker"):
        ok = subprocess.run(["docker", "compose", "version"], capture_output=True)
        if ok.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise StackError("neither `docker compose` nor `docker-compose` is installed")


def used_subnets() -> list[str]:
    """Subnets of every existing docker network."""
    ids = subprocess.run(["docker", "network", "ls", "-q"], capture_output=True, text=True,
                         check=True).stdout.split()
    if not ids:
        return []
    out = subprocess.run(["docker", "network", "inspect", "-f",
                          "{{range .IPAM.Config}}{{.Subnet}} {{end}}", *ids],
                         capture_output=True, text=True, check=True).stdout
    return out.split()


def free_prefix() -> str:
    """First 172.X (X = 29, 30, 31, 27, 26, 25) whose X.1-3 /24s no docker network uses."""
    used = used_subnets()
    for x in (29, 30, 31, 27, 26, 25):
        if not any(s.startswith(f"172.{x}.") or s.startswith("172.16.0.0/12") for s in used):
            return f"172.{x}"
    raise StackError(f"no free 172.x prefix for the three networks (in use: {used})")


class Stack:
    """One compose project: up, watch, down. Containers are looked up by compose labels."""

    def __init__(self, project: str, files: list[Path], env: dict[str, str], run_dir: Path):
        self.project, self.files, self.env, self.run_dir = project, files, env, run_dir
        self.cmd = [*compose_command(), "-p", project]
        for f in files:
            self.cmd += ["-f", str(f)]
        self.health_seen: dict[str, list[str]] = {s: [] for s in SERVICES}
        self.exit_codes: dict[str, int | None] = {}
        self.quiet = False          # stop printing health changes once the device is done

    def compose(self, *args: str, check: bool = True, capture: bool = True,
                timeout: float | None = None) -> subprocess.CompletedProcess[str]:
        p = subprocess.run([*self.cmd, *args], env=self.env, capture_output=capture, text=True,
                           timeout=timeout, cwd=PROJECT)
        if check and p.returncode != 0:
            raise StackError(explain_compose_error((p.stderr or "") + (p.stdout or "")))
        return p

    def containers(self) -> dict[str, dict[str, Any]]:
        """service -> {id, status, health, exit_code} for this project's containers."""
        ids = subprocess.run(["docker", "ps", "-aq", "--filter",
                              f"label=com.docker.compose.project={self.project}"],
                             capture_output=True, text=True).stdout.split()
        if not ids:
            return {}
        fmt = ('{{index .Config.Labels "com.docker.compose.service"}}|{{.Id}}|{{.State.Status}}|'
               '{{if .State.Health}}{{.State.Health.Status}}{{end}}|{{.State.ExitCode}}')
        out = subprocess.run(["docker", "inspect", "-f", fmt, *ids], capture_output=True,
                             text=True).stdout
        res = {}
        for line in out.splitlines():
            f = line.split("|")
            if len(f) != 5 or not f[4].lstrip("-").isdigit():
                continue           # a container removed while being inspected
            res[f[0]] = {"id": f[1], "status": f[2], "health": f[3], "exit_code": int(f[4])}
        return res

    def observe(self) -> dict[str, dict[str, Any]]:
        """Poll the containers once and remember every health state each service reached."""
        cs = self.containers()
        for svc, c in cs.items():
            seen = self.health_seen.setdefault(svc, [])
            if c["health"] and c["health"] not in seen:
                seen.append(c["health"])
                if not self.quiet:
                    say(f"{svc}: {c['health']}")
            if c["status"] in ("exited", "dead"):
                self.exit_codes[svc] = c["exit_code"]
        return cs

    def save_logs(self) -> None:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        for svc in SERVICES:
            p = self.compose("logs", "--no-color", svc, check=False)
            (logs / f"{svc}.log").write_text((p.stdout or "") + (p.stderr or ""))

    def down(self) -> list[str]:
        """Remove containers, networks and volumes; return what is still left (should be [])."""
        self.compose("down", "-v", "--remove-orphans", "-t", "10", check=False, timeout=180)
        left = subprocess.run(["docker", "ps", "-aq", "--filter",
                               f"label=com.docker.compose.project={self.project}"],
                              capture_output=True, text=True).stdout.split()
        left += subprocess.run(["docker", "network", "ls", "-q", "--filter",
                                f"label=com.docker.compose.project={self.project}"],
                               capture_output=True, text=True).stdout.split()
        return left


def explain_compose_error(text: str) -> str:
    """One line for the usual compose failures; the last error line otherwise."""
    rules = [(r"port is already allocated|address already in use", "a port is already in use"),
             (r"Pool overlaps|overlaps with other one", "a docker network overlaps the subnets"
              " (set ADAPTSLAM_NET_PREFIX)"),
             (r"is unhealthy", "a service failed its health check"),
             (r"pull access denied|registry-1\.docker\.io|Pulling ",
              "an image is missing (run `make images`); there is no registry to pull from"),
             (r"Cannot connect to the Docker daemon", "the Docker engine is not running")]
    for pat, msg in rules:
        if re.search(pat, text):
            detail = [ln for ln in text.splitlines() if re.search(pat, ln)][:1]
            return f"{msg}: {detail[0].strip() if detail else ''}".rstrip(": ")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "docker-compose failed"


def follow_logs(stack: Stack, service: str, stop: threading.Event) -> threading.Thread:
    """Stream `service`'s log lines to stdout (progress) until it exits or `stop` is set."""
    def run() -> None:
        while not stop.is_set():
            c = stack.containers().get(service)
            if c and c["status"] != "created":
                break
            time.sleep(0.3)
        c = stack.containers().get(service)
        if not c:
            return
        p = subprocess.Popen(["docker", "logs", "-f", c["id"]], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, errors="replace")
        assert p.stdout is not None
        for line in p.stdout:
            print(f"  {service}| {line.rstrip()[:200]}", flush=True)
            if stop.is_set():
                break
        p.terminate()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def netem_counters(stack: Stack) -> dict[str, dict[str, int]]:
    """Interface counters of netem's data interfaces (read inside the netem container)."""
    c = stack.containers().get("netem")
    if not c or c["status"] != "running":
        return {}
    script = ('. /run/adaptslam/ifaces.env; for v in DEVICE_NET EDGE_NET; do'
              ' eval d=\\$ADAPTSLAM_IF_$v; s=/sys/class/net/$d/statistics;'
              ' echo $v $(cat $s/tx_bytes $s/tx_packets $s/rx_bytes $s/rx_packets); done')
    out = subprocess.run(["docker", "exec", c["id"], "sh", "-c", script], capture_output=True,
                         text=True).stdout
    res = {}
    for line in out.splitlines():
        f = line.split()
        if len(f) == 5:
            res[f[0].lower()] = dict(zip(("tx_bytes", "tx_packets", "rx_bytes", "rx_packets"),
                                         map(int, f[1:]), strict=True))
    return res


SAMPLER = r"""
import json, os, sys, time
dev, out = sys.argv[1], sys.argv[2]
st = f"/sys/class/net/{dev}/statistics/"
with open(out, "a", buffering=1) as f:
    while True:
        b = int(open(st + "tx_bytes").read()); p = int(open(st + "tx_packets").read())
        f.write(json.dumps({"t": time.monotonic(), "tx_bytes": b, "tx_packets": p}) + "\n")
        time.sleep(0.2)
"""


def start_sampler(stack: Stack, run_id: str) -> None:
    """Sample netem's uplink egress counters (edge_net interface) every 0.2 s inside the
    container, on CLOCK_MONOTONIC — the clock of netem's interval log — into
    results/<run-id>/netem-samples.jsonl (independent of netem's own accounting)."""
    c = stack.containers().get("netem")
    if not c:
        return
    subprocess.run(["docker", "exec", "-d", c["id"], "sh", "-c",
                    '. /run/adaptslam/ifaces.env; exec python -c "$0" "$ADAPTSLAM_IF_EDGE_NET"'
                    f' /results/{run_id}/netem-samples.jsonl', SAMPLER], capture_output=True)


# ---------------------------------------------------------------- one run
def _write_json(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


def _uplink_so_far(run_dir: Path) -> tuple[int, float]:
    """(uplink intervals logged, uplink bytes delivered) from netem's interval log."""
    p = run_dir / "netem-intervals.jsonl"
    if not p.is_file():
        return 0, 0.0
    n, b = 0, 0.0
    for line in p.read_text().splitlines():
        if '"up"' in line and '"record"' not in line:
            with_b = re.search(r'"bytes": (\d+)', line)
            n += 1
            b += float(with_b.group(1)) if with_b else 0.0
    return n, b


def run_stack(args: argparse.Namespace, run_dir: Path) -> dict[str, Any]:
    """Bring the stack up, wait for the device and the evaluation, tear it down; the record."""
    env = dict(os.environ)
    prefix = env.get("ADAPTSLAM_NET_PREFIX") or free_prefix()
    env.update({
        "ADAPTSLAM_NET_PREFIX": prefix, "ADAPTSLAM_RUN_ID": args.run_id,
        "ADAPTSLAM_TRACE": args.trace, "ADAPTSLAM_SEQUENCE": args.sequence,
        "ADAPTSLAM_POLICY": args.policy, "ADAPTSLAM_MODE": args.mode,
        "ADAPTSLAM_SEED": str(args.seed),
        "ADAPTSLAM_LINK_SCALE": str(args.link_scale), "ADAPTSLAM_TIME_SCALE": str(args.time_scale),
        "ADAPTSLAM_DELAY_MS": str(args.delay_ms), "ADAPTSLAM_EVAL_TIMEOUT_S": str(args.timeout),
        "ADAPTSLAM_HOST_SHARED": str(args.shared), "ADAPTSLAM_HOST_CACHE": str(args.cache),
        "ADAPTSLAM_HOST_RESULTS": str(args.results)})
    for var in ("ADAPTSLAM_APP_IMAGE", "ADAPTSLAM_NETEM_IMAGE", "ADAPTSLAM_EVAL_IMAGE"):
        img = env.get(var)
        if not img:
            raise StackError(f"{var} is not set (scripts/build-images.sh prints it)")
        if subprocess.run(["docker", "image", "inspect", img], capture_output=True).returncode:
            raise StackError(f"image {img} is missing: run `make images`")
    files = [PROJECT / "compose.yaml"] + ([PROJECT / "docker/compose.probe.yaml"]
                                          if args.probe else [])
    # extra override files (colon-separated), e.g. to try a different command for a service
    files += [Path(f) for f in env.get("ADAPTSLAM_COMPOSE_EXTRA", "").split(":") if f]
    project = "adaptslam_" + re.sub(r"[^a-z0-9]", "", args.run_id.lower())[-40:]
    stack = Stack(project, files, env, run_dir)
    rec: dict[str, Any] = {"run_id": args.run_id, "project": project, "net_prefix": prefix,
                           "compose": " ".join(stack.cmd[:2]), "probe": args.probe,
                           "trace": args.trace, "sequence": args.sequence,
                           "policy": args.policy, "mode": args.mode, "seed": args.seed,
                           "device_sets": args.device_set,
                           "link_scale": args.link_scale, "time_scale": args.time_scale,
                           "images": {k: env[k] for k in env if k.endswith("_IMAGE")}}
    failure, counters, t0 = None, {}, time.monotonic()
    stop_logs = threading.Event()
    try:
        say(f"starting the stack (compose project {project}, subnets {prefix}.1-3.0/24)")
        up = subprocess.Popen([*stack.cmd, "up", "-d", "--no-build"], env=env, cwd=PROJECT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        follow_logs(stack, "device", stop_logs)
        while up.poll() is None:
            stack.observe()
            time.sleep(0.5)
        up_out = up.stdout.read() if up.stdout else ""
        if up.returncode != 0:
            raise StackError(explain_compose_error(up_out))
        rec["up_s"] = round(time.monotonic() - t0, 1)
        start_sampler(stack, args.run_id)
        say(f"all services started after {rec['up_s']} s; the device is running")
        last_status = time.monotonic()
        while True:
            cs = stack.observe()
            dev = cs.get("device")
            if dev and dev["status"] in ("exited", "dead"):
                break
            for svc in ("evaluation", "netem", "edge"):
                c = cs.get(svc)
                if c is None or c["status"] in ("exited", "dead"):
                    code = None if c is None else c["exit_code"]
                    raise StackError(f"the {svc} container died (exit {code}) while the device"
                                     f" was running; see {run_dir}/logs/{svc}.log")
            if time.monotonic() - t0 > args.timeout:
                raise StackError(f"the device did not finish within {args.timeout:.0f} s")
            if time.monotonic() - last_status > 15:
                n, b = _uplink_so_far(run_dir)
                say(f"... {time.monotonic() - t0:.0f} s, netem uplink: {n} intervals, "
                    f"{b / 1e6:.2f} MB delivered")
                last_status = time.monotonic()
            time.sleep(1.0)
        rec["device_s"] = round(time.monotonic() - t0, 1)
        stack.quiet = True
        say(f"device finished (exit {stack.exit_codes.get('device')}) after "
            f"{rec['device_s']} s; waiting for the evaluation's report")
        counters = netem_counters(stack)
        deadline = time.monotonic() + (0 if args.probe else args.eval_grace)
        while time.monotonic() < deadline:
            c = stack.observe().get("evaluation")
            if c is None or c["status"] in ("exited", "dead"):
                break
            time.sleep(1.0)
        else:
            if not args.probe:
                failure = (f"the evaluation got no run end within {args.eval_grace:.0f} s of "
                           "the device's exit; stopped (SIGTERM), it evaluated the run as "
                           "incomplete from the records it had")
                stack.compose("stop", "-t", "60", "evaluation", check=False, timeout=120)
        counters = netem_counters(stack) or counters
        stack.compose("stop", "-t", "15", "edge", "netem", check=False, timeout=120)
        stack.observe()
        if stack.exit_codes.get("device") != 0:
            failure = failure or (f"the device exited with {stack.exit_codes.get('device')}; "
                                  f"see {run_dir}/logs/device.log")
        elif stack.exit_codes.get("evaluation") not in (0, None):
            failure = failure or (f"the evaluation exited with "
                                  f"{stack.exit_codes['evaluation']}; see logs/evaluation.log")
    except StackError as e:
        failure = str(e)
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        stop_logs.set()
        with contextlib.suppress(Exception):
            stack.observe()
        with contextlib.suppress(Exception):
            stack.save_logs()
        say("removing containers and networks")
        left = stack.down()
    rec.update({"failure": failure, "exit_codes": stack.exit_codes,
                "health_seen": stack.health_seen,
                "all_healthy": all("healthy" in stack.health_seen.get(s, []) for s in SERVICES),
                "netem_counters_end": counters, "left_running": left,
                "wall_s": round(time.monotonic() - t0, 1)})
    return rec


def adopt_evaluation(results: Path, run_dir: Path, run_id: str, since: float) -> str | None:
    """If the evaluation wrote this run under an id of its own (the device did not send our
    run id), move its files into results/<run-id>/; returns the id it had used."""
    if (run_dir / "report.md").is_file():
        return None
    mine = f"/results/{run_id}/device"
    for d in results.iterdir():
        if not d.is_dir() or d == run_dir or d.stat().st_mtime < since:
            continue
        try:
            summ = json.loads((d / "summary.json").read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if summ.get("out_dir") != mine:
            continue
        for f in d.iterdir():
            if not (run_dir / f.name).exists():
                shutil.move(str(f), run_dir / f.name)
        with contextlib.suppress(OSError):
            d.rmdir()
        return d.name
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-id", required=True)
    p.add_argument("--trace", required=True)
    p.add_argument("--sequence", required=True)
    p.add_argument("--policy", required=True)
    p.add_argument("--mode", required=True)
    p.add_argument("--seed", type=int, default=0, help="trial seed (run.seed, selection.seed)")
    p.add_argument("--device-set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra device config override (repeatable): written to "
                   "<run>/device-sets.txt, which the device reads with --set-file")
    p.add_argument("--link-scale", type=float, default=1.0)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--delay-ms", type=float, default=20.0)
    p.add_argument("--timeout", type=float, default=3600.0, help="device run limit, s")
    p.add_argument("--eval-grace", type=float, default=300.0,
                   help="how long the evaluation may take after the device ended, s")
    p.add_argument("--probe", action="store_true",
                   help="data-path probe instead of SLAM (docker/compose.probe.yaml)")
    p.add_argument("--shared", type=Path, required=True, help="host shared data root")
    p.add_argument("--cache", type=Path, required=True, help="host cache root (renders)")
    p.add_argument("--results", type=Path, required=True, help="host results root")
    args = p.parse_args(argv)
    # make's/CI's SIGTERM takes the same clean-up path as Ctrl-C (containers always removed)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    bad = [o for o in args.device_set if "=" not in o or not o.split("=", 1)[0].strip()]
    if bad:
        p.error(f"--device-set expects KEY=VALUE, got {bad[0]!r}")
    run_dir = args.results / args.run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "INCOMPLETE").write_text("running\n")
    (run_dir / "device-sets.txt").write_text(
        "# device config overrides of this run (scripts/stack.py --device-set)\n"
        + "".join(f"{o}\n" for o in args.device_set))
    started = time.time() - 5
    try:
        rec = run_stack(args, run_dir)
    except StackError as e:  # before anything was started
        rec = {"run_id": args.run_id, "failure": str(e), "left_running": []}
    rec["evaluation_id"] = adopt_evaluation(args.results, run_dir, args.run_id, started)
    rec["path_check"] = verify_path(run_dir, rec.get("netem_counters_end") or {})
    report = run_dir / "report.md"
    if not rec.get("failure") and not args.probe and not report.is_file():
        rec["failure"] = "the evaluation wrote no report.md"
    if not rec.get("failure") and args.probe and not (run_dir / "probe-recv.json").is_file():
        rec["failure"] = "the probe receiver wrote no probe-recv.json"
    rec["status"] = "incomplete" if rec.get("failure") else "complete"
    _write_json(run_dir / "stack.json", rec)
    if rec["failure"]:
        (run_dir / "INCOMPLETE").write_text(rec["failure"] + "\n")
    else:
        (run_dir / "INCOMPLETE").unlink(missing_ok=True)
    pc = rec["path_check"]
    if pc.get("device_zenoh_bytes"):
        say(f"data path: netem forwarded {pc['netem_up_payload_bytes'] / 1e6:.3f} MB TCP payload"
            f" up, device sent {pc['device_zenoh_bytes'] / 1e6:.3f} MB over Zenoh "
            f"(ratio {pc['bytes_ratio']:.3f}); capacity: {pc['capacity_violations']} of "
            f"{pc['capacity_intervals_checked']} intervals above +5 %, max "
            f"{pc['max_bytes_over_capacity']:.3f}× (busy intervals {pc['busy_intervals']}); "
            f"per second: {pc['per_second'].get('violations', 0)} of "
            f"{pc['per_second'].get('windows', 0)} 1-s windows above +5 %, max "
            f"{pc['per_second'].get('max_ratio', 0):.3f}×")
    else:
        say(f"data path: not verified ({pc.get('reason') or pc.get('device_bytes_source')})")
    if rec.get("left_running"):
        say(f"warning: still present after down: {rec['left_running']}")
    say(f"results in {run_dir}/:")
    for f in sorted(run_dir.iterdir()):
        print(f"    {f.name}{'/' if f.is_dir() else ''}")
    if not args.probe:
        print(headline(run_dir))
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            d = json.loads((run_dir / "device" / "summary.json").read_text())
            if d.get("dropped", 0) > 0.1 * max(1, d.get("frames", 0)):
                say(f"note: the device dropped {d['dropped']} of {d['frames']} frames (slower "
                    f"than real time × {args.time_scale} here); a smaller TIME_SCALE (e.g. "
                    f"{args.time_scale / 4:g}) slows the sequence and the trace together")
    if rec["failure"]:
        say(f"error: {rec['failure']} (partial results kept, marked INCOMPLETE)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
