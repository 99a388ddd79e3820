"""How many trials of the paper's sweeps fit a wall-time budget on this machine.

The issue's rule is "10 trials each unless the budget of time says fewer — report N"; this
prices every sweep per trial from the wall times of runs already stored (this machine's, or
imported from docs/results) and finds the largest N that fits. A run is paced at the camera
rate (compose runs at 1/time_scale), so its wall time is its played seconds × an overhead:
a run of a kind already stored (experiments.eta) is priced by that kind's mean; a kind never
run by its edge path's mean wall/played ratio over the stored runs (start-up, evaluation).
Runs shared by two sweeps (table1 = fig2's V102 stereo cells) are counted once.

Pure: durations and stored walls come in as dicts; `sequence_seconds` is the one reader.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import fmean
from typing import Any

from experiments.eta import Kind, kind_of, spec_fields, spec_kind
from experiments.sweeps import RunSpec, Sweep

PAPER_SWEEPS = ("fig2", "fig3", "fig4", "fig5", "fig6", "table1")
COMPOSE_JOBS = 1        # one compose stack at a time (the testbed's ports and namespaces)


def sequence_seconds(name: str) -> tuple[float, float]:
    """(played seconds, camera rate Hz) of a catalogue sequence from its shared camera
    timestamps (a named render such as "V102-0-degraded" plays its base sequence's)."""
    import numpy as np

    from adaptslam.paths import shared_root
    from sequences.catalogue import get_entry

    try:
        entry = get_entry(name)
    except ValueError:
        entry = get_entry(name.split("-", 1)[0])
    csv = bool(entry.shared_copy)
    path = (shared_root() / entry.shared_copy / "mav0" / "cam0" / "data.csv" if csv
            else shared_root() / entry.cam_timestamps)
    try:
        ns = np.loadtxt(path, delimiter="," if csv else None, comments="#", usecols=0,
                        dtype=np.int64, ndmin=1)
    except ValueError as e:
        raise ValueError(f"{path}: not one integer ns timestamp per line ({e})") from None
    if ns.size < 2:
        raise ValueError(f"{path}: fewer than 2 camera timestamps")
    span = float(ns[-1] - ns[0]) * 1e-9
    return span, (ns.size - 1) / span


@dataclass(frozen=True)
class WallModel:
    """Wall seconds of a run: its kind's stored mean, else played s × its edge's ratio."""

    by_kind: Mapping[Kind, float]
    ratio_by_edge: Mapping[str, float]
    samples: int

    def price(self, spec: RunSpec, played_s: float) -> tuple[float | None, str]:
        """(seconds or None when nothing to go by, "kind" | "ratio" | "none")."""
        k = spec_kind(spec)
        if k in self.by_kind:
            return self.by_kind[k], "kind"
        ratio = self.ratio_by_edge.get(spec.edge)
        if ratio is None and self.ratio_by_edge:
            ratio = fmean(self.ratio_by_edge.values())
        if ratio is None:
            return None, "none"
        return ratio * played_s, "ratio"


def played_seconds(spec: RunSpec | Mapping[str, Any],
                   durations: Mapping[str, tuple[float, float]]) -> float:
    """Wall seconds the run plays its sequence for: sequence span (a frame cap shortens it)
    over its time scale. `spec`: a RunSpec or a stored spec dict."""
    d = spec if isinstance(spec, Mapping) else spec_fields(spec)
    span, rate = durations[str(d["sequence"])]
    if d.get("max_frames") is not None:
        span = min(span, int(d["max_frames"]) / rate)
    return span / float(d.get("time_scale") or 1.0)


def fit_wall_model(stored: Sequence[tuple[Mapping[str, Any], float]],
                   durations: Mapping[str, tuple[float, float]]) -> WallModel:
    """From (stored spec dict, wall s) of complete runs; runs of sequences without a duration
    count for their kind only."""
    walls: dict[Kind, list[float]] = defaultdict(list)
    ratios: dict[str, list[float]] = defaultdict(list)
    for spec, wall in stored:
        walls[kind_of(spec)].append(wall)
        if spec.get("sequence") in durations:
            ratios[str(spec.get("edge"))].append(wall / played_seconds(spec, durations))
    return WallModel({k: fmean(v) for k, v in walls.items()},
                     {e: fmean(v) for e, v in ratios.items()}, len(stored))


@dataclass
class SweepCost:
    """One sweep's price per trial and what is already stored at the revision asked."""

    name: str
    jobs: int
    runs_per_trial: int
    wall_per_trial_s: float
    priced_by_ratio: int = 0        # runs of a kind never stored (priced by their edge ratio)
    unpriced: int = 0               # nothing stored at all to go by
    stored: dict[int, int] = field(default_factory=dict)   # trials N -> runs stored of N·rpt

    @property
    def complete_trials(self) -> int:
        """Largest N whose N·runs_per_trial runs are all stored."""
        return max((n for n, k in self.stored.items() if k == n * self.runs_per_trial),
                   default=0)


@dataclass
class BudgetPlan:
    """The largest N within the budget and the cost of N = 1…max_trials (deduplicated)."""

    budget_s: float
    sweeps: list[SweepCost]
    total_s: dict[int, float]             # trials N -> wall s of every sweep at N
    remaining_s: dict[int, float]         # trials N -> wall s still to run at the revision
    n_fit: int                            # largest N with total_s[N] ≤ budget (0: none)
    fill: dict[str, int] = field(default_factory=dict)   # sweep -> trials, budget filled
    fill_s: float = 0.0                   # wall s of `fill`


def _fill(runs: Mapping[str, list[tuple[str, int, float]]], start: int, budget_s: float,
          max_trials: int) -> tuple[dict[str, int], float]:
    """From `start` trials of every sweep, add one trial at a time to the sweep with the
    fewest trials (then the cheapest next trial) while it fits; a run already counted by
    another sweep costs nothing again. runs: sweep -> [(key, trial, wall s)]."""
    n = {name: start for name in runs}
    counted = {k for rs in runs.values() for k, t, _ in rs if t < start}
    spent = sum({k: w for rs in runs.values() for k, t, w in rs if t < start}.values())

    def step(name: str) -> float:
        return sum(w for k, t, w in runs[name] if t == n[name] and k not in counted)

    while True:
        fits = [nm for nm in runs if n[nm] < max_trials and spent + step(nm) <= budget_s]
        if not fits:
            return n, spent
        nm = min(fits, key=lambda x: (n[x], step(x)))
        spent += step(nm)
        counted |= {k for k, t, _ in runs[nm] if t == n[nm]}
        n[nm] += 1


def plan_budget(sweeps: Sequence[Sweep], budget_s: float, model: WallModel,
                durations: Mapping[str, tuple[float, float]], done_keys: set[str],
                jobs: int = 2, max_trials: int = 10,
                edges: Mapping[str, str] | None = None) -> BudgetPlan:
    """Price N = 1…max_trials of every sweep (on its default edge path, or edges[name] as
    `adaptslam sweep NAME --edge` would; compose sweeps one stack at a time, the others
    `jobs` at a time). `done_keys`: RunSpec keys complete at the revision asked. A run in
    two sweeps is priced in the first only."""
    if budget_s <= 0:
        raise ValueError(f"budget must be > 0 s, got {budget_s}")
    if jobs < 1 or max_trials < 1:
        raise ValueError("jobs and max_trials must be ≥ 1")
    costs: list[SweepCost] = []
    per_run: dict[str, tuple[float, int]] = {}       # key -> (wall s / jobs, trial)
    runs: dict[str, list[tuple[str, int, float]]] = {}
    for sw in sweeps:
        sj = COMPOSE_JOBS if sw.edge == "compose" else jobs
        specs = sw.expand(trials=max_trials, edge=(edges or {}).get(sw.name))
        first = [s for s in specs if s.seed == 0]
        c = SweepCost(sw.name, sj, len(first), 0.0)
        for s in specs:
            secs, how = model.price(s, played_seconds(s, durations))
            w = (secs or 0.0) / sj
            if s.seed == 0:
                c.wall_per_trial_s += w
                c.priced_by_ratio += how == "ratio"
                c.unpriced += how == "none"
            runs.setdefault(sw.name, []).append((s.key, s.seed, w))
            per_run.setdefault(s.key, (w, s.seed))        # the first sweep prices it
        for n in range(1, max_trials + 1):
            c.stored[n] = sum(1 for s in specs if s.seed < n and s.key in done_keys)
        costs.append(c)
    trials = range(1, max_trials + 1)
    total = {n: sum(w for w, t in per_run.values() if t < n) for n in trials}
    remaining = {n: sum(w for k, (w, t) in per_run.items() if t < n and k not in done_keys)
                 for n in trials}
    fit = max((n for n in total if total[n] <= budget_s), default=0)
    fill, fill_s = _fill(runs, fit, budget_s, max_trials)
    return BudgetPlan(budget_s, costs, total, remaining, fit, fill, fill_s)


def describe(plan: BudgetPlan, rev: str | None, samples: int) -> str:
    """The plan as a table and a verdict line (hours)."""
    h = 3600.0
    shown = sorted({1, 3, max(plan.total_s)} | ({plan.n_fit} if plan.n_fit else set()))
    at = rev or "HEAD"
    head = (f"| sweep | runs/trial | jobs | wall/trial | stored at {at} (runs of "
            f"N={plan.n_fit or 1}) | trials complete at {at} | "
            + " | ".join(f"N={n}" for n in shown) + " |")
    lines = [head, "|" + "---|" * (6 + len(shown))]
    for c in plan.sweeps:
        n = plan.n_fit or 1
        note = f" ({c.priced_by_ratio} by ratio)" if c.priced_by_ratio else ""
        note += f" ({c.unpriced} unpriced)" if c.unpriced else ""
        cells = " | ".join(f"{c.wall_per_trial_s * k / h:.2f} h" for k in shown)
        lines.append(f"| {c.name} | {c.runs_per_trial} | {c.jobs} | "
                     f"{c.wall_per_trial_s / h:.2f} h{note} | {c.stored[n]}/{c.runs_per_trial * n}"
                     f" | {c.complete_trials} | {cells} |")
    lines.append("| **all (runs shared by two sweeps once)** | | | | | | " +
                 " | ".join(f"**{plan.total_s[k] / h:.2f} h**" for k in shown) + " |")
    if plan.n_fit:
        verdict = (f"Largest N for every sweep within {plan.budget_s / h:.1f} h: **{plan.n_fit}**"
                   f" ({plan.total_s[plan.n_fit] / h:.2f} h); "
                   f"{plan.remaining_s[plan.n_fit] / h:.2f} h of it not yet stored at "
                   f"{rev or 'HEAD'}.")
    else:
        verdict = (f"Not even N = 1 fits {plan.budget_s / h:.1f} h "
                   f"(N = 1 costs {plan.total_s[1] / h:.2f} h).")
    if plan.fill and any(v > plan.n_fit for v in plan.fill.values()):
        verdict += (" Filling the rest (fewest trials first, then the cheapest): "
                    + ", ".join(f"{k} N={v}" for k, v in plan.fill.items())
                    + f" ({plan.fill_s / h:.2f} h).")
    n10 = max(plan.total_s)
    tail = (f"N = {n10} for every sweep: {plan.total_s[n10] / h:.1f} h. Priced from "
            f"{samples} stored runs; front-end cache fills (≈ 1 min per sequence, once per "
            "machine) not included.")
    return "\n".join([*lines, "", verdict, tail])
