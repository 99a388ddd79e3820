"""How long a sweep's remaining runs will take, from the wall time of runs already stored
(this machine's, or imported from docs/results): a run lasts about as long as its sequence
plays (paced; compose at 1/time_scale), so runs of the same sequence, edge path, time scale
and frame cap are the estimate."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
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


Kind = tuple[Any, ...]


def kind_of(spec: Mapping[str, Any]) -> Kind:
    """(sequence, edge, time scale, frame cap) of a stored spec dict: runs of one kind last
    about as long as each other."""
    return (spec.get("sequence"), spec.get("edge"), float(spec.get("time_scale") or 1.0),
            spec.get("max_frames"))


def spec_fields(spec: RunSpec) -> dict[str, Any]:
    """A RunSpec as the dict a stored run carries, with its time scale even when 1 (the
    spec dict leaves a time scale of 1 out)."""
    return spec.spec_dict() | {"time_scale": spec.time_scale}


def spec_kind(spec: RunSpec) -> Kind:
    """kind_of a RunSpec."""
    return kind_of(spec_fields(spec))


def stored_walls(store: Any) -> list[tuple[str, dict[str, Any], float]]:
    """(run_id, spec dict, wall s) of every complete stored run that has both."""
    out = []
    for r in store.runs(status="complete"):
        spec = r["extra"].get("spec")
        wall = store.metrics(r["run_id"]).get(WALL_METRIC, (None, ""))[0]
        if isinstance(spec, dict) and wall:
            out.append((r["run_id"], spec, float(wall)))
    return out


def estimate(todo: Sequence[RunSpec], store: Any, jobs: int) -> Estimate:
    """Wall time of `todo` at `jobs` runs at a time: Σ mean stored wall time of each run's
    kind / jobs (the machine has 2 cores and a paced run uses ≈ 0.7–0.95 of one)."""
    walls: dict[Kind, list[float]] = defaultdict(list)
    for _, spec, wall in stored_walls(store):
        walls[kind_of(spec)].append(wall)
    secs, known, used = 0.0, 0, set()
    for s in todo:
        k = spec_kind(s)
        if walls.get(k):
            secs += fmean(walls[k]) / max(1, jobs)
            known += 1
            used.add(k)
    return Estimate(secs, known, len(todo) - known, sum(len(walls[k]) for k in used))
