"""`adaptslam report`, `adaptslam evaluate`, `adaptslam results` and `adaptslam ablation` (heavy
imports stay inside the handlers)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
from pathlib import Path
from typing import Any

DB_NAME = "results.sqlite"


def register(subparsers: Any) -> None:
    """Add the `report`, `evaluate`, `results` and `ablation` commands."""
    pr = subparsers.add_parser(
        "report", help="tables, Markdown + PNG plots and run.rrd from stored runs or a run dir",
        description=(
            "Two modes. (1) --run-dir DIR: evaluate one device out dir (trajectory.txt, "
            "summary.json, telemetry.jsonl if present): RMS ATE/RPE against the sequence's "
            "ground truth (SE(3) alignment; Sim(3) for monocular), telemetry metrics, one run "
            "row + metric rows in the results store, report.md, trajectory/ATE/latency/link "
            "PNGs and run.rrd (rerun) in --out (default: the run dir). (2) otherwise: print a "
            "table of the stored runs (all, or --runs ID...) and write report.md, "
            "ate_by_policy.png (box plots over trials) and latency_by_policy.png (Table I "
            "layout) into --out (default <results>/report)."),
    )
    pr.add_argument("--runs", nargs="+", metavar="ID", help="run ids to include (default all)")
    pr.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <results>/{DB_NAME})")
    pr.add_argument("--out", type=Path, default=None, help="output folder")
    pr.add_argument("--run-dir", type=Path, default=None,
                    help="evaluate this device out dir instead of reporting stored runs")
    pr.add_argument("--gt", default=None,
                    help="ground truth (catalogue name, csv or TUM file) for --run-dir; "
                    "default: from summary.json's sequence")
    pr.add_argument("--run-id", default=None, help="run id to store --run-dir under")
    pr.add_argument("--no-rrd", action="store_true", help="skip writing run.rrd")
    pr.add_argument("--no-store", action="store_true", help="do not write the results store")
    pr.add_argument("--paper", action="store_true",
                    help="write the paper-reproduction report (experiments.paper_report) from "
                    "the store into --out (default <results>/paper)")
    pr.add_argument("--json", action="store_true", help="print the result as JSON")
    pr.set_defaults(func=_report)

    pe = subparsers.add_parser(
        "evaluate", help="collector service: telemetry → metrics, store, report, run.rrd",
        description=(
            "Open a Zenoh session on the management network (--listen and/or --connect "
            "endpoints, e.g. tcp/0.0.0.0:7450), subscribe to telemetry/** from device, edge and "
            "netem, count + log malformed messages, and when a device sends its 'run end' "
            "event evaluate that run into <out>/<run-id>/ (telemetry.jsonl, summary.json, "
            "report.md, PNGs, run.rrd) and the results store. With --until-run-end it exits "
            "after --expect-devices runs have ended (for compose); runs still open at "
            "--timeout are evaluated as incomplete."),
    )
    pe.add_argument("--listen", nargs="+", default=[], metavar="EP", help="endpoints to listen on")
    pe.add_argument("--connect", nargs="+", default=[], metavar="EP", help="endpoints to connect")
    pe.add_argument("--out", type=Path, default=None, help="results root (default <results>)")
    pe.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <out>/{DB_NAME})")
    pe.add_argument("--expect-devices", type=int, default=1, help="runs to wait for (default 1)")
    pe.add_argument("--until-run-end", action="store_true",
                    help="exit once --expect-devices runs ended (else run until Ctrl-C)")
    pe.add_argument("--timeout", type=float, default=None,
                    help="give up after this many seconds (open runs → incomplete)")
    pe.add_argument("--no-rrd", action="store_true", help="skip writing run.rrd")
    live = pe.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="also stream live to a new viewer")
    live.add_argument("--rerun-connect", default=None, metavar="URL",
                      help="also stream live to a viewer, e.g. rerun+http://host:9876/proxy")
    pe.set_defaults(func=_evaluate)

    pa = subparsers.add_parser(
        "results", help="carry sweep results across machines: export/import docs/results/*.jsonl",
        description=(
            "The results store (<results>/results.sqlite) stays on one machine. `export` merges "
            "its complete sweep runs into one JSON-lines archive per sweep and code revision "
            "(default docs/results/<sweep>@<rev12>.jsonl, meant to be committed; a legacy "
            "<sweep>.jsonl is split and removed); `import` adds archived runs to "
            "the store, so `adaptslam sweep NAME --trials N --snapshot-at REV` on a new machine "
            "runs only the trials still missing at revision REV, and `adaptslam paper-report` "
            "pools them. Importing never overwrites a run the store already holds. Export first "
            "stores each edge run's loop audit (experiments.loop_audit) from its run folder, so "
            "reports built from the archive alone keep the per-run edge-map tables."),
    )
    pa.add_argument("action", choices=("export", "import"))
    pa.add_argument("files", nargs="*", type=Path,
                    help="import: archive files (default docs/results/*.jsonl)")
    pa.add_argument("--db", type=Path, default=None,
                    help=f"results store (default <results>/{DB_NAME})")
    pa.add_argument("--sweeps", nargs="+", default=None, metavar="NAME",
                    help="export: only these sweeps (default every sweep in the store)")
    pa.add_argument("--out", type=Path, default=None,
                    help="archive folder: export writes <OUT>/<sweep>@<rev12>.jsonl, import reads "
                    "<OUT>/*.jsonl when no files are given (default docs/results)")
    pa.set_defaults(func=_results)

    pb = subparsers.add_parser(
        "ablation", help="an ablation sweep's runs against its base sweep's, from the archives",
        description=(
            "Compare two results archives (BASE, ABLATION: docs/results/<sweep>@<rev12>.jsonl "
            "files, or their names `<sweep>@<rev>` looked up in docs/results): cells matched "
            "by sequence, mode, constraint, policy and l_loc, on the seeds both hold (--seeds "
            "all: every trial). Prints each cell's device and edge-map RMS ATE on both sides, "
            "where the edge maps end and their wrong loops; the ablation's effect per policy "
            "(reduction of the ATE against the base, mean over sequences, 95 % bootstrap CI); "
            "and --policy against --baseline inside each archive. Needs no run folders."),
    )
    pb.add_argument("base", metavar="BASE", help="archive of the base sweep")
    pb.add_argument("ablation", metavar="ABLATION", help="archive of the ablation sweep")
    pb.add_argument("--policy", default="adaptslam", help="policy A of the contrast (adaptslam)")
    pb.add_argument("--baseline", default="orbbuf", help="policy B of the contrast (orbbuf)")
    pb.add_argument("--seeds", choices=("common", "all"), default="common",
                    help="trials to compare: the seeds both archives hold (default) or all")
    pb.add_argument("--json", action="store_true",
                    help="one JSON object (cells, effects, contrasts) instead of tables")
    pb.set_defaults(func=_ablation)


def _default_db(db: Path | None, root: Path) -> Path:
    return db if db is not None else root / DB_NAME


def _report(args: argparse.Namespace) -> int:
    from adaptslam.paths import results_root

    if args.run_dir is not None:
        from evaluation.groundtruth import load_groundtruth
        from evaluation.report import write_run_report

        if not args.run_dir.is_dir():
            raise FileNotFoundError(f"--run-dir {args.run_dir}: not a folder")
        gt = load_groundtruth(args.gt) if args.gt else None
        db = None if args.no_store else _default_db(args.db, results_root())
        res = write_run_report(args.run_dir, out_dir=args.out, db=db, gt=gt,
                               run_id=args.run_id, rrd=not args.no_rrd)
        if args.json:
            print(json.dumps({k: res[k] for k in ("run_id", "status", "files", "seconds",
                                                  "notes")}, indent=1))
        else:
            ate = res["metrics"].get("ate_rmse", (None, ""))[0]
            print(f"run {res['run_id']}: ATE RMSE {ate if ate is None else f'{ate:.4f} m'}, "
                  f"{res['seconds']:.2f} s; report {res['files']['report']}")
            for n in res["notes"]:
                print(f"  note: {n}")
        return 0
    from evaluation.report import write_runs_report

    db = _default_db(args.db, results_root())
    if args.paper:
        from experiments.paper_report import write_paper_report

        if not db.is_file():
            raise FileNotFoundError(f"results store {db} does not exist")
        res = write_paper_report(db, args.out if args.out is not None
                                 else results_root() / "paper")
        print(json.dumps(res, indent=1, default=str) if args.json
              else f"paper report {res.get('report')}")
        return 0
    if not db.is_file():
        raise FileNotFoundError(f"results store {db} does not exist (evaluate a run first)")
    out = args.out if args.out is not None else results_root() / "report"
    res = write_runs_report(db, out, args.runs)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"{res['runs']} runs; report {res['files']['report']}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from adaptslam.paths import results_root
    from evaluation.collector import Collector
    from wire.session import open_session

    logging.basicConfig(level=logging.INFO, format="%(asctime)s evaluate %(message)s")
    if not args.listen and not args.connect:
        raise ValueError("evaluate: give --listen and/or --connect endpoints")
    if args.expect_devices < 1:
        raise ValueError("--expect-devices must be ≥ 1")
    root = args.out if args.out is not None else results_root()
    root.mkdir(parents=True, exist_ok=True)
    live = None
    if args.spawn or args.rerun_connect:
        from evaluation.rerun_log import RunRecorder

        live = RunRecorder(None, spawn=args.spawn, connect=args.rerun_connect)
    session = open_session(args.listen, args.connect)
    col = Collector(session, root, db=_default_db(args.db, root), rrd=not args.no_rrd,
                    live=live).start()
    logging.info("listening on telemetry/** (listen=%s connect=%s)", args.listen, args.connect)
    # `docker stop` / kill: evaluate what arrived (a run without its end event: incomplete)
    signal.signal(signal.SIGTERM, lambda *_: col.request_stop())
    try:
        if args.until_run_end:
            done = col.wait_runs(args.expect_devices, args.timeout)
        else:
            done = col.wait_runs(1 << 30, args.timeout)
    except KeyboardInterrupt:
        done = col.results
    finally:
        col.close()
        session.close()
        if live is not None:
            live.close()
    for r in done:
        logging.info("run %s (%s): %s → %s", r["run_id"], r["device_id"], r["status"],
                     r["out_dir"])
    logging.info("received %d messages, %d malformed", col.received, col.malformed.count)
    return 0 if len(done) >= (args.expect_devices if args.until_run_end else 0) else 1


def _results(args: argparse.Namespace) -> int:
    from collections import defaultdict

    from adaptslam.paths import PROJECT_ROOT, results_root
    from evaluation.archive import export_sweep, import_runs
    from evaluation.store import ResultsStore

    db = _default_db(args.db, results_root())
    folder = args.out or PROJECT_ROOT / "docs" / "results"
    with ResultsStore(db) as st:
        if args.action == "import":
            files = args.files or sorted(folder.glob("*.jsonl"))
            if not files:
                raise ValueError(f"results import: no archive files (looked in {folder})")
            for f in files:
                c = import_runs(st, f)
                print(f"{f}: {c.added} runs added, {c.unchanged} already stored"
                      + (f", {c.conflicts} differ from the stored run (kept the store's)"
                         if c.conflicts else ""))
            print(f"store: {db}")
            return 0
        if args.files:
            raise ValueError("results export writes <out>/<sweep>@<rev>.jsonl; give --out, "
                             "not files")
        from experiments.loop_audit import store_run_audits

        stored, bad = store_run_audits(st)     # the loop audit travels with the run
        if stored or bad:
            print(f"loop audit stored with {stored} runs (from their run folders)"
                  + (f"; {bad} run folders not auditable" if bad else ""))
        by_sweep: dict[str, list[str]] = defaultdict(list)
        for r in st.runs(status="complete"):
            sweep = r["extra"].get("sweep")
            if sweep and (args.sweeps is None or sweep in args.sweeps):
                by_sweep[str(sweep)].append(r["run_id"])
        if not by_sweep:
            raise ValueError(f"results export: no complete sweep runs in {db}"
                             + (f" for {', '.join(args.sweeps)}" if args.sweeps else ""))
        for sweep, ids in sorted(by_sweep.items()):
            c, files = export_sweep(st, folder, sweep, ids)
            names = ", ".join(f.name for f in files)
            print(f"{sweep}: {c.added} runs added, {c.replaced} updated, {c.unchanged} unchanged"
                  f" -> {folder}/ {names}")
    return 0


def _ablation(args: argparse.Namespace) -> int:
    from adaptslam.paths import PROJECT_ROOT
    from evaluation.archive import find_archive, read_archive
    from experiments import ablation as ab

    folder = PROJECT_ROOT / "docs" / "results"
    paths = [find_archive(n, folder) for n in (args.base, args.ablation)]
    base, abl = (ab.run_points(read_archive(p), str(p)) for p in paths)
    out = ab.compare(base, abl, args.policy, args.baseline, args.seeds)
    if not out["cells"]:
        raise ValueError(f"ablation: {paths[0].name} and {paths[1].name} share no cell "
                         "(sequence, mode, constraint, policy, l_loc)")
    if args.json:
        print(json.dumps({"base": str(paths[0]), "ablation": str(paths[1]), **out},
                         default=float))
        return 0
    print(ab.markdown(paths[0].name, paths[1].name, out["cells"], out["effects"],
                      out["contrasts"]))
    return 0
