"""How long a sweep's remaining runs will take, from the wall time of runs already stored
(this machine's, or imported from docs/results): a run lasts about as long as its sequence
plays (paced; compose at 1/time_scale), so runs of the same sequence, edge path, time scale
and frame cap are the estimate."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import fmean
from typing import Any

from experiments.sweeps import RunSpec

WALL_METRIC = "run_wall_s"


@dataclass
class Estimate:
    """Seconds of wall time for the runs with a stored kind; the others are counted apart."""

    seconds: float
    estimated: int          # runs with a stored run of their kind
    unknown: int            # runs without one (not in `seconds`)
    samples: int            # stored runs the estimate rests on

    def describe(self, jobs: int) -> str:
        if not self.estimated:
            return "no stored run of these kinds yet: no time estimate"
        tail = f"; {self.unknown} runs of kinds never run here not counted" if self.unknown else ""
        return (f"≈ {self.seconds / 60:.0f} min of wall time at --jobs {jobs} (from the wall "
                f"times of {self.samples} stored runs{tail})")


def _kind(spec: dict[str, Any]) -> tuple[Any, ...]:
    return (spec.get("sequence"), spec.get("edge"), float(spec.get("time_scale") or 1.0),
            spec.get("max_frames"))


def estimate(todo: Sequence[RunSpec], store: Any, jobs: int) -> Estimate:
    """Wall time of `todo` at `jobs` runs at a time: Σ mean stored wall time of each run's
    kind / jobs (the machine has 2 cores and a paced run uses ≈ 0.7–0.95 of one)."""
    walls: dict[tuple[Any, ...], list[float]] = defaultdict(list)
    for r in store.runs(status="complete"):
        spec = r["extra"].get("spec")
        wall = store.metrics(r["run_id"]).get(WALL_METRIC, (None, ""))[0]
        if isinstance(spec, dict) and wall:
            walls[_kind(spec)].append(float(wall))
    secs, known, used = 0.0, 0, set()
    for s in todo:
        k = _kind(s.spec_dict() | {"time_scale": s.time_scale})
        if walls.get(k):
            secs += fmean(walls[k]) / max(1, jobs)
            known += 1
            used.add(k)
    return Estimate(secs, known, len(todo) - known, sum(len(walls[k]) for k in used))
