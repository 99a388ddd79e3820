"""`adaptslam sweep` (run the paper's sweeps, resumable), `adaptslam paper-report` and
`adaptslam loop-audit` (the edge's loops of runs against ground truth)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

DB_NAME = "results.sqlite"


def register(subparsers: Any) -> None:
    """Add the `sweep`, `sweep-budget`, `paper-report`, `loop-audit`, `window-stats`, `span-ate`,
    `upload-replay` and `loop-replay` commands."""
    from experiments.sweeps import SWEEPS

    names = ", ".join(SWEEPS)
    ps = subparsers.add_parser(
        "sweep", help="run a sweep reproducing a figure/table of the paper (resumable)",
        description=(
            f"Run sweep NAME ({names}; `list` prints them with their run counts). Each run is "
            "a subprocess `adaptslam run` (fig6: scripts/run-trace.sh through the containers) "
            "evaluated into the results store under a stable key (hash of its spec); runs "
            "already complete there are skipped, so an interrupted sweep resumes. Failures are "
            "stored as incomplete with their error. Trials are seeds 0..N-1, ordered so all "
            "cells get trial 0 first. Tip: `nice -n 10 adaptslam sweep ...` on a shared box."),
    )
    ps.add_argument("name", help=f"sweep name ({names}) or `list`")
    ps.add_argument("--trials", type=int, default=None, help="trials per cell (default 10)")
    ps.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    ps.add_argument("--sequences", nargs="+", default=None, metavar="SEQ",
                    help="restrict/replace the sequences (e.g. euroc-micro)")
    ps.add_argument("--policies", nargs="+", default=None, metavar="P",
                    help="restrict the policies")
    ps.add_argument("--constraints", nargs="+", default=None, metavar="C",
                    help="restrict the upload constraints: unlimited, 80 (Mbit/s), foot1, 0.5")
    ps.add_argument("--modes", nargs="+", default=None, metavar="M",
                    help="restrict the SLAM modes: V (stereo), VI (stereo-inertial)")
    ps.add_argument("--l-locs", nargs="+", type=int, default=None, metavar="N",
                    help="restrict the local-map sizes of a sweep that varies them "
                    "(fig3: 10 15 20 25 30)")
    ps.add_argument("--max-frames", type=int, default=None,
                    help="play only the first N frames (a reduced run; reported separately)")
    ps.add_argument("--edge", choices=("none", "inproc"), default=None,
                    help="override the edge path of an in-process sweep (default inproc)")
    ps.add_argument("--max-runs", type=int, default=None, help="stop after this many runs")
    ps.add_argument("--timeout", type=float, default=3600.0, help="per-run timeout, s")
    ps.add_argument("--dry-run", action="store_true",
                    help="print the plan (to run / already complete) and exit")
    ps.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <results>/{DB_NAME})")
    ps.add_argument("--no-progress", action="store_true", help="plain lines, no progress bar")
    ps.add_argument("--snapshot", action="store_true",
                    help="run from an export of the committed HEAD (<results>/snapshots/<rev>) "
                    "so edits made to the work tree meanwhile do not change the code mid-sweep; "
                    "every run records the revision")
    ps.add_argument("--snapshot-at", default=None, metavar="REV",
                    help="run from the snapshot of revision REV (a prefix of its <results>/"
                    "snapshots/ folder name, else of a commit, exported now): more trials of a "
                    "sweep at the code its first runs used, so the report pools them (sections "
                    "are per revision; `adaptslam results import docs/results/*.jsonl` brings "
                    "the committed trials into the store first)")
    ps.set_defaults(func=_sweep)

    pb = subparsers.add_parser(
        "sweep-budget", help="how many trials of the paper's sweeps fit a wall-time budget",
        description=(
            "Price one trial of each sweep on this machine from the wall times of the runs in "
            "the results store (a kind of run never stored: played seconds × its edge path's "
            "mean wall/played ratio), find the largest N for every sweep within --hours, and "
            "say how much of it is already stored at --rev. Runs shared by two sweeps "
            "(table1 = fig2's V102 stereo cells) count once. Import docs/results first "
            "(`adaptslam results import`) so the prices rest on many runs."),
    )
    pb.add_argument("--hours", type=float, default=6.0, help="budget, h (default 6: issue 9)")
    pb.add_argument("--sweeps", nargs="+", default=None, metavar="NAME",
                    help="sweeps to price (default the paper's: fig2 fig3 fig4 fig5 fig6 "
                    "table1)")
    pb.add_argument("--edge", nargs="+", default=["fig2=none", "table1=none"],
                    metavar="SWEEP=EDGE", help="edge path a sweep is run on, as `sweep "
                    "--edge` (default fig2=none table1=none: the report's sections of record)")
    pb.add_argument("--rev", default=None,
                    help="count stored runs of this code revision (a commit prefix, as "
                    "`sweep --snapshot-at`; default: runs stored without one)")
    pb.add_argument("--jobs", type=int, default=2, help="in-process runs at a time (2)")
    pb.add_argument("--max-trials", type=int, default=10, help="price N up to this (10)")
    pb.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <results>/{DB_NAME})")
    pb.set_defaults(func=_sweep_budget)

    pr = subparsers.add_parser(
        "paper-report", help="results/paper/REPORT.md: our numbers beside the paper's",
        description=(
            "From the results store: per sweep, mean/std/95% CI of RMS ATE (Table I: local-map "
            "latency) per cell, the paper's claims beside ours with a verdict (reproduced / "
            "direction only / not reproduced / insufficient data; the rule is in the report), "
            "box plots per policy, and which sequences were real images or renders."),
    )
    pr.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <results>/{DB_NAME})")
    pr.add_argument("--out", type=Path, default=None, help="folder (default <results>/paper)")
    pr.add_argument("--sweeps", nargs="+", default=None, metavar="NAME",
                    help="only these sweeps")
    pr.add_argument("--name", default="REPORT.md", help="file name (default REPORT.md)")
    pr.add_argument("--preamble", type=Path, default=None,
                    help="Markdown file inserted after the title (e.g. timings, caveats)")
    pr.set_defaults(func=_paper_report)

    pa = subparsers.add_parser(
        "loop-audit", help="the edge's loops of runs vs ground truth (revisits, true/false)",
        description=(
            "For each run folder (a device output with global_map.txt): the revisits the "
            "uploaded keyframes offered (pairs > --gap-s apart within --radius-m and "
            "--angle-deg by ground truth), the loops the edge accepted and how many were true, "
            "and the edge's loop funnel (queries, retrieved, PnP-verified, accepted)."),
    )
    pa.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    pa.add_argument("--sequence", required=True, help="catalogue name of the runs' sequence")
    pa.add_argument("--gap-s", type=float, default=10.0, help="min time apart, s (10)")
    pa.add_argument("--radius-m", type=float, default=1.0, help="max distance, m (1.0)")
    pa.add_argument("--angle-deg", type=float, default=30.0, help="max rotation, deg (30)")
    out = pa.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="one JSON object per run")
    out.add_argument("--markdown", action="store_true",
                     help="one Markdown table, a row per run: policy (upload policy), trace, "
                     "device and edge-map ATE, dropped frames, keyframes made and acked, "
                     "resends, edge keyframe span, frames > 5 s from the edge map, loops")
    pa.set_defaults(func=_loop_audit)

    pw = subparsers.add_parser(
        "window-stats", help="local-map windows of device runs (K_loc, K_fixed, BA coverage)",
        description=(
            "For each run folder (a sweep run, or an `adaptslam run --out` folder) read "
            "local_mapping.jsonl, one line per keyframe with the K_loc and K_fixed the policy "
            "chose and what the local BA did, and print: BAs run and not applied, mean "
            "|K_loc| (new keyframe excluded) and |K_fixed|, the share of BAs that fixed nothing, "
            "map points per BA and observations per point, how often k-1 was in K_loc, and the "
            "median K_loc age in keyframes; beside the run's RMS ATE and lost frames."),
    )
    pw.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    pw_out = pw.add_mutually_exclusive_group()
    pw_out.add_argument("--json", action="store_true", help="one JSON object per run")
    pw_out.add_argument("--by-policy", action="store_true",
                        help="one row per (sweep, policy, l_loc): the means over its runs")
    pw.set_defaults(func=_window_stats)

    ps = subparsers.add_parser(
        "span-ate", help="two upload policies' edge maps compared over the span both cover",
        description=(
            "For sweep run folders with an edge map (device/global_map.txt), pair the runs that "
            "differ only in the upload policy (same sweep, revision, sequence, mode, "
            "constraint, seed) and give both maps' RMS ATE over their own keyframes (Fig. 4's "
            "metric) and over the time span both maps cover, each re-aligned to ground truth "
            "there; then the claim (reduction of POLICY's ATE against BASELINE's, mean over "
            "sequences, bootstrap CI, verdict) on both. Folders that cannot be paired are "
            "named on stderr."))
    ps.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    ps.add_argument("--policy", default="adaptslam", help="upload policy A (adaptslam)")
    ps.add_argument("--baseline", default="orbbuf", help="upload policy B (orbbuf)")
    ps.add_argument("--json", action="store_true", help="one JSON object per pair")
    ps.set_defaults(func=_span_ate)

    pu = subparsers.add_parser(
        "upload-replay", help="replay the upload policies on a recorded keyframe graph",
        description=(
            "Replay Problem 2 (the upload decision) offline on GRAPH, the file `adaptslam run "
            "--record-graph` writes: keyframes arrive at their recorded times with their final "
            "covisibility, and every window each policy picks under a budget of --fraction of "
            "the run's keyframe rate (equal sizes; what is picked is on the edge next window). "
            "Prints where each policy's edge map ends and how far it trails the device, so the "
            "upload rule can be studied without tracking, the link or the edge."),
    )
    pu.add_argument("graph", type=Path, metavar="GRAPH")
    pu.add_argument("--fraction", type=float, nargs="+", default=[0.36],
                    help="budget per window as a share of the keyframe rate (default 0.36, "
                    "Fig. 6 foot1's uploaded share); several values make several tables")
    pu.add_argument("--horizon-s", type=float, nargs="+", default=[0.0], metavar="S",
                    help="candidate horizons in sequence seconds, 0 = none (default 0)")
    pu.add_argument("--policies", nargs="+",
                    default=["adaptslam", "orbbuf", "drop_oldest", "random"])
    pu.add_argument("--window-s", type=float, default=1.0, help="upload window, s (1)")
    pu.set_defaults(func=_upload_replay)

    pl = subparsers.add_parser(
        "loop-replay", help="replay the edge's loop closing on kept edge stores vs ground truth",
        description=(
            "Feed the keyframe uploads kept in each STORE (`adaptslam run --edge inproc "
            "--edge-store FILE`, or a compose run's edge store) through a fresh edge map, as "
            "the edge service does, once per --variant of the edge parameters. Each accepted "
            "loop is judged by its relative pose against ground truth: wrong when off by more "
            "than --wrong-m or --wrong-deg. Prints the loop funnel, wrong loops, the worst "
            "loop error and the edge map's RMS ATE per variant, then the wrong loops."),
    )
    pl.add_argument("stores", nargs="+", type=Path, metavar="STORE")
    pl.add_argument("--sequence", required=True, help="catalogue name of the stores' sequence")
    pl.add_argument("--device", default=None, help="device id (default: the store's only one)")
    pl.add_argument("--variant", action="append", default=[], metavar="NAME[:K=V,...]",
                    help="edge parameters to replay with, e.g. 'strict:map.loop_min_inliers=60'"
                    " (repeatable; map.* are MapParams). Default: one variant, 'as-is'")
    pl.add_argument("--wrong-m", type=float, default=0.3, help="wrong loop: error > m (0.3)")
    pl.add_argument("--wrong-deg", type=float, default=5.0,
                    help="wrong loop: error > degrees (5)")
    pl.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="also write every row and loop as JSON lines to FILE")
    pl.set_defaults(func=_loop_replay)


def _db(db: Path | None) -> Path:
    from adaptslam.paths import results_root

    return db if db is not None else results_root() / DB_NAME


def _sweep(args: argparse.Namespace) -> int:
    from adaptslam.paths import results_root
    from evaluation.store import ResultsStore
    from experiments import runner, snapshot
    from experiments.sweeps import SWEEPS, get_sweep

    if args.snapshot_at and args.snapshot:
        raise ValueError("--snapshot and --snapshot-at exclude each other")
    if (args.snapshot or args.snapshot_at) and not args.dry_run:
        import os
        import sys

        if args.snapshot_at:
            snap, rev = snapshot.snapshot_at(results_root() / "snapshots", args.snapshot_at)
        else:
            snap, rev = snapshot.export_snapshot(results_root() / "snapshots")
        argv = [a for i, a in enumerate(sys.argv[1:]) if a != "--snapshot"
                and not a.startswith("--snapshot-at")
                and (i == 0 or sys.argv[i] != "--snapshot-at")]
        for i, a in enumerate(argv[:-1]):           # paths must survive the chdir
            if a == "--db":
                argv[i + 1] = str(Path(argv[i + 1]).resolve())
            elif a.startswith("--db="):
                argv[i] = "--db=" + str(Path(a[5:]).resolve())
        print(f"sweep: running from snapshot {snap} (rev {rev[:12]})", flush=True)
        os.chdir(snap)
        os.execve(sys.executable, [sys.executable, "-m", "adaptslam.cli", *argv],
                  snapshot.snapshot_env(rev))
    if (args.snapshot or args.snapshot_at) and args.dry_run:    # plan as the snapshot would
        import os

        rev = snapshot.resolve_commit(args.snapshot_at or "HEAD") or args.snapshot_at
        os.environ[snapshot.CODE_REV_ENV] = rev
    if args.name == "list":
        for s in SWEEPS.values():
            print(f"{s.name:7s} {len(s.expand()):5d} runs (N={s.trials})  {s.title}")
        return 0
    if args.jobs < 1:
        raise ValueError("--jobs must be ≥ 1")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError("--max-frames must be ≥ 1")
    sweep = get_sweep(args.name)
    edge = args.edge
    if edge is not None and sweep.edge == "compose":
        raise ValueError(f"sweep {sweep.name} runs through the compose testbed; --edge does "
                         "not apply")
    specs = sweep.expand(args.trials, tuple(args.sequences) if args.sequences else None,
                         tuple(args.policies) if args.policies else None, args.max_frames, edge,
                         tuple(args.constraints) if args.constraints else None,
                         tuple(args.modes) if args.modes else None,
                         tuple(args.l_locs) if args.l_locs else None)
    db = _db(args.db)
    if args.dry_run:
        from experiments.eta import estimate

        with ResultsStore(db) as st:
            todo, skip = runner.plan(specs, st, args.max_runs)
            eta = estimate(todo, st, args.jobs)
        print(f"sweep {sweep.name}: {len(specs)} runs, {len(skip)} complete, {len(todo)} to run")
        print("  time: " + eta.describe(args.jobs))
        for s in todo:
            print(f"  {s.key}  {s.describe()}")
        return 0
    try:
        summary = runner.run_specs(specs, db, results_root() / "sweeps", jobs=args.jobs,
                                   timeout_s=args.timeout, max_runs=args.max_runs,
                                   progress=not args.no_progress)
    except runner.SweepUnavailableError as e:
        raise ValueError(f"sweep {sweep.name}: {e}") from None
    done = summary.completed
    print(f"sweep {sweep.name}: {summary.planned} runs planned, {summary.skipped} already "
          f"complete, {len(done)} completed now, {len(summary.failed)} failed, "
          f"{summary.seconds:.0f} s")
    if done:
        secs = sorted(o.seconds for o in done)
        print(f"  per run: mean {sum(secs) / len(secs):.0f} s, max {secs[-1]:.0f} s")
    for o in summary.failed[:20]:
        print(f"  FAILED {o.spec.key} {o.spec.describe()}: {o.error}")
    print(f"  store: {db}; report: adaptslam paper-report --db {db}")
    return 0 if not summary.failed else 1


def _sweep_budget(args: argparse.Namespace) -> int:
    from evaluation.store import ResultsStore
    from experiments import budget, snapshot
    from experiments.eta import stored_walls
    from experiments.sweeps import get_sweep

    names = args.sweeps or list(budget.PAPER_SWEEPS)
    sweeps = [get_sweep(n) for n in names]
    edges = {}
    for item in args.edge:
        name, sep, edge = item.partition("=")
        if not sep or edge not in ("none", "inproc"):
            raise ValueError(f"--edge {item!r}: expected SWEEP=none or SWEEP=inproc")
        if get_sweep(name).edge == "compose":
            raise ValueError(f"--edge {item!r}: {name} runs through the compose testbed")
        edges[name] = edge
    db = _db(args.db)
    if not db.is_file():
        raise FileNotFoundError(f"results store {db} does not exist (`adaptslam results "
                                "import` or run a sweep first)")
    rev = (snapshot.resolve_commit(args.rev) or args.rev) if args.rev else None
    needed = {s.sequence for sw in sweeps for s in sw.expand(trials=1)}
    with ResultsStore(db) as st:
        stored = stored_walls(st)
    durations = {}
    for name in sorted(needed | {str(d.get("sequence")) for _, d, _ in stored}):
        try:
            durations[name] = budget.sequence_seconds(name)
        except (ValueError, OSError):
            if name in needed:          # a stored run of an unknown sequence only loses its
                raise                   # ratio sample; a sweep's own sequence must be priced
    model = budget.fit_wall_model([(d, w) for _, d, w in stored], durations)
    tail = f"-{rev[:12]}" if rev else ""
    done = {rid[:-len(tail)] if tail else rid for rid, _, _ in stored
            if (rid.endswith(tail) if tail else "-" not in rid)}
    plan = budget.plan_budget(sweeps, args.hours * 3600.0, model, durations, done,
                              jobs=args.jobs, max_trials=args.max_trials, edges=edges)
    print(budget.describe(plan, rev[:7] if rev else None, model.samples))
    return 0


def _paper_report(args: argparse.Namespace) -> int:
    from adaptslam.paths import results_root
    from experiments.paper_report import write_paper_report
    from experiments.sweeps import get_sweep

    db = _db(args.db)
    if not db.is_file():
        raise FileNotFoundError(f"results store {db} does not exist (run a sweep first)")
    for n in args.sweeps or []:
        get_sweep(n)
    out = args.out if args.out is not None else results_root() / "paper"
    pre = args.preamble.read_text(encoding="utf-8") if args.preamble else ""
    res = write_paper_report(db, out, args.sweeps, filename=args.name, preamble=pre)
    print(f"{res['runs']} sweep runs; report {res['report']}")
    for c in res["claims"]:
        print(f"  [{c['verdict']}] {c['claim']}")
    return 0


def _upload_replay(args: argparse.Namespace) -> int:
    from experiments.upload_replay import load_stream, markdown, replay
    from slam.selection import get_policy

    try:
        stream = load_stream(args.graph)
    except ValueError as e:
        print(f"upload-replay: {e}")
        return 2
    for f in args.fraction:
        try:
            rows = [replay(stream, get_policy(p), fraction=f, window_s=args.window_s,
                           horizon_s=h or None, name=p)
                    for h in args.horizon_s for p in args.policies]
        except ValueError as e:
            print(f"upload-replay: {e}")
            return 2
        print(markdown(rows, f) + "\n")
    return 0


def _loop_replay(args: argparse.Namespace) -> int:
    import json
    from dataclasses import asdict

    from device.run import camera_of
    from experiments import loop_replay as lr
    from sequences import load_sequence

    try:
        variants = [lr.parse_variant(v) for v in (args.variant or ["as-is"])]
        params = [(name, lr.edge_params_with(sets)) for name, sets in variants]
        uploads = [(s, lr.load_uploads(s, args.device)) for s in args.stores]
    except ValueError as e:
        print(f"loop-replay: {e}")
        return 2
    seq = load_sequence(args.sequence)
    T_B_C = camera_of(seq)[1].T_B_C0rect
    j = lr.Judgement(args.wrong_m, args.wrong_deg)
    out = args.json.open("w", encoding="utf-8") if args.json else None
    for store, ups in uploads:
        rows, wrong = [], []
        for name, p in params:
            res = lr.replay(ups, p)
            loops = lr.judge(res.loops, ups, seq.groundtruth, T_B_C)
            verified = lr.judge(res.verified, ups, seq.groundtruth, T_B_C)
            rows.append(lr.summary_row(name, res, loops, verified,
                                       lr.edge_map_ate(res, seq.groundtruth, T_B_C), j))
            table = lr.wrong_table(loops, j)
            if table:
                wrong.append(f"Wrong loops, {name}:\n\n{table}")
            if out is not None:
                out.write(json.dumps({"store": str(store), **rows[-1], **{
                    key: [{k: v for k, v in asdict(lc).items() if k != "T_cand_query"}
                          for lc in ls] for key, ls in (("loops", loops),
                                                         ("verified", verified))}}) + "\n")
        print(lr.markdown(str(store), rows) + "\n")
        for w in wrong:
            print(w + "\n")
    if out is not None:
        out.close()
    return 0


def _window_stats(args: argparse.Namespace) -> int:
    import json

    from experiments.window_stats import MissingWindowFileError, markdown, run_window_stats

    rows = []
    for d in args.runs:
        try:
            rows.append(run_window_stats(d))
        except MissingWindowFileError as e:   # a run still going, or older code: say, go on
            print(f"window-stats: skipped {e}", file=sys.stderr)
    if not rows:
        raise ValueError("window-stats: none of the run folders has a local_mapping.jsonl")
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(markdown(rows, by_policy=args.by_policy))
    return 0


def _span_ate(args: argparse.Namespace) -> int:
    import json

    from experiments.span_ate import markdown, pair_rows, run_pairs
    from sequences import load_groundtruth

    runs, skipped = run_pairs(args.runs)
    for m in skipped:
        print(f"span-ate: skipped {m}", file=sys.stderr)
    rows = pair_rows(runs, args.policy, args.baseline, load_groundtruth)
    if not rows:
        raise ValueError(f"span-ate: no pair of {args.policy} and {args.baseline} runs among "
                         f"the {len(args.runs)} folders")
    if args.json:
        for r in rows:
            print(json.dumps(r, default=float))
        return 0
    print(markdown(rows, args.policy, args.baseline))
    return 0


def _loop_audit(args: argparse.Namespace) -> int:
    import json

    from experiments.loop_audit import AuditParams, audit_run, markdown_table, run_row
    from sequences import load_groundtruth

    gt = load_groundtruth(args.sequence)
    p = AuditParams(gap_s=args.gap_s, radius_m=args.radius_m, angle_deg=args.angle_deg)
    if args.markdown:
        print(markdown_table([run_row(d, gt, p) for d in args.runs]))
        return 0
    for d in args.runs:
        r = audit_run(d, gt, p)
        if args.json:
            print(json.dumps({"run": str(d), **r}))
            continue
        rec = "-" if r["recall"] is None else f"{r['recall']:.2f}"
        f = r["loop_stats"]
        print(f"{d}: {r['keyframes']} keyframes, {r['revisit_queries']} revisit queries "
              f"({r['revisit_pairs']} pairs); loops {r['loops']} ({r['true_loops']} true, "
              f"{r['false_loops']} false); queries closed {r['queries_closed']} (recall {rec}); "
              f"funnel queries {f.get('queries', '?')} retrieved {f.get('retrieved', '?')} "
              f"verified {f.get('verified', '?')} accepted {f.get('accepted', '?')} "
              f"(refused: spread {f.get('rejected_spread', 0)}, "
              f"support {f.get('rejected_support', 0)}, "
              f"validation {f.get('rejected_validation', 0)}, "
              f"depth {f.get('rejected_depth', 0)})")
        c = r.get("coverage")
        if c:
            print(f"  edge keyframes span {c['first_kf_s']:.1f}-{c['last_kf_s']:.1f} s of "
                  f"{c['trajectory_s']:.1f} s; gap p50 {c['gap_p50_s']:.2f} s, max "
                  f"{c['gap_max_s']:.1f} s; {100 * c['far_frames']:.0f} % of frames > 5 s "
                  "from an edge keyframe")
    return 0
