"""The paper's quantitative claims (§VIII) and the rule that judges ours against them.

Statistic of a claim over the cells it averages (sequence × mode, or traces, ...):
  reduction  1 − mean(ATE_AdaptSLAM) / mean(ATE_baseline) per cell, averaged over the cells
             (the paper: "reduces the RMS ATE compared with X by p%, averaged over ...");
  increase   mean(ATE at a) / mean(ATE at b) − 1 (Fig. 3: l_loc 30 → 10);
  ratio      mean(latency A) / mean(latency B) (Table I).
95% CI: percentile bootstrap (2000 resamples, fixed seed) resampling the trials of every
group independently. Verdict rule (stated in the report):
  reproduced        our mean has the paper's sign (for ratios: same side of 1), our 95% CI
                    excludes the null (0; 1 for ratios) AND overlaps the paper's value ±50%
                    (relative: [0.5 p, 1.5 p]);
  inconclusive      same sign and the CI overlaps the band, but it also contains the null:
                    our trials cannot tell the effect from noise;
  direction only    same sign, the CI misses the paper's value ±50% but excludes the null:
                    a significant effect in the paper's direction, of another size;
  not reproduced    opposite sign (or zero), or a CI that misses the band and contains the
                    null;
  insufficient data fewer than 2 trials in a group, or a cell missing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

BOOTSTRAP = 2000
TOLERANCE = 0.5                     # relative band around the paper's value
MIN_TRIALS = 2
Verdict = Literal["reproduced", "inconclusive", "direction only", "not reproduced",
                  "insufficient data"]
VERDICT_RULE = (
    "**reproduced** if our mean has the paper's sign (ratios: the same side of 1) and our 95% "
    "bootstrap CI excludes the null (0, or 1 for ratios) and overlaps the paper's value ±50% "
    "(relative); **inconclusive** if the sign matches and the CI overlaps that band but also "
    "contains the null (noise cannot be ruled out); **direction only** if the sign matches, "
    "the CI misses the band but excludes the null; **not reproduced** if the sign is opposite "
    "or the CI misses the band and contains the null; **insufficient data** with fewer than 2 "
    "trials in a group or missing cells. With few trials the bootstrap CI is itself rough: "
    "read N and the CI.")


@dataclass(frozen=True)
class Estimate:
    """Statistic, its 95% CI, and the number of cells / trials behind it."""

    value: float
    lo: float
    hi: float
    cells: int
    min_trials: int


def mean_std_ci(x: Sequence[float]) -> tuple[float, float, float, float]:
    """(mean, sample std, CI low, CI high) — 95% t-interval of the mean (NaN for n < 2)."""
    a = np.asarray(x, np.float64)
    if a.size == 0:
        return (np.nan, np.nan, np.nan, np.nan)
    m = float(a.mean())
    if a.size < 2:
        return (m, np.nan, np.nan, np.nan)
    from scipy import stats

    s = float(a.std(ddof=1))
    h = float(stats.t.ppf(0.975, a.size - 1)) * s / np.sqrt(a.size)
    return (m, s, m - h, m + h)


def _boot_means(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    idx = rng.integers(0, x.size, size=(BOOTSTRAP, x.size))
    return x[idx].mean(axis=1)


def estimate(kind: str, pairs: Sequence[tuple[Sequence[float], Sequence[float]]],
             seed: int = 0) -> Estimate | None:
    """Statistic over cells; each cell is (values A, values B), A = AdaptSLAM / numerator.
    None if there is no cell or a group is empty."""
    cells = [(np.asarray(a, np.float64), np.asarray(b, np.float64)) for a, b in pairs]
    if not cells or any(a.size == 0 or b.size == 0 for a, b in cells):
        return None
    rng = np.random.default_rng(seed)
    point, boots = [], []
    for a, b in cells:
        ma, mb = a.mean(), b.mean()
        ba, bb = _boot_means(a, rng), _boot_means(b, rng)
        with np.errstate(divide="ignore", invalid="ignore"):
            if kind == "reduction":
                point.append(1.0 - ma / mb)
                boots.append(1.0 - ba / bb)
            elif kind == "increase":
                point.append(ma / mb - 1.0)
                boots.append(ba / bb - 1.0)
            elif kind == "ratio":
                point.append(ma / mb)
                boots.append(ba / bb)
            else:
                raise ValueError(f"unknown claim kind {kind!r}")
    bt = np.mean(np.stack(boots), axis=0)
    bt = bt[np.isfinite(bt)]
    lo, hi = (np.percentile(bt, [2.5, 97.5]) if bt.size else (np.nan, np.nan))
    return Estimate(float(np.mean(point)), float(lo), float(hi), len(cells),
                    int(min(min(a.size, b.size) for a, b in cells)))


def verdict(kind: str, paper: float, est: Estimate | None) -> Verdict:
    """Judge `est` against the paper's value by the rule in the module docstring."""
    if est is None or est.min_trials < MIN_TRIALS or not np.isfinite(est.value):
        return "insufficient data"
    ref = 1.0 if kind == "ratio" else 0.0
    ours, theirs = np.sign(est.value - ref), np.sign(paper - ref)
    if ours == 0 or ours != theirs:
        return "not reproduced"
    band = sorted((ref + (paper - ref) * (1 - TOLERANCE), ref + (paper - ref) * (1 + TOLERANCE)))
    significant = est.lo > ref if theirs > 0 else est.hi < ref
    if np.isfinite(est.lo) and est.lo <= band[1] and est.hi >= band[0]:
        return "reproduced" if significant else "inconclusive"
    return "direction only" if significant else "not reproduced"


@dataclass(frozen=True)
class Claim:
    """One claim: statistic of `policy` vs `baseline` over the cells selected by `where`."""

    sweep: str
    text: str
    kind: Literal["reduction", "increase", "ratio"]
    paper: float                    # fraction (0.70 = 70%) or ratio
    policy: str = "adaptslam"
    baseline: str = ""
    metric: str = "ate_rmse"
    where: tuple[tuple[str, object], ...] = ()     # spec field equalities selecting cells
    against: tuple[tuple[str, object], ...] = ()   # for "increase": fields of group B
    # used instead of `metric` when no run of the sweep section recorded `metric` (the report
    # says which one it judged)
    fallback: str | None = None
    # a breakdown of a claim by this spec field (Fig. 2 per SLAM mode): judged only in
    # sections whose runs span several values of it (else it repeats the claim it splits)
    breakdown_of: str | None = None


GLOBAL_MAP_METRIC = "global_map_ate_rmse"    # RMS ATE of the edge's global map (Fig. 4)
DEVICE_ATE_METRIC = "ate_rmse"               # RMS ATE of the device trajectory
METRIC_LABELS = {
    GLOBAL_MAP_METRIC: "RMS ATE of the edge's global map (the keyframes uploaded to the edge, "
                       "after its global optimisation / loop closing; global_map.txt)",
    DEVICE_ATE_METRIC: "RMS ATE of the device trajectory (every tracked frame; trajectory.txt)",
}


_T1 = {"random": 133.0, "drop_oldest": 139.9, "orbbuf": 149.3, "bruteforce": 863.4,
       "orbslam3": 556.4, "adaptslam": 162.8}
TABLE1_PAPER_MS: dict[str, tuple[float, float]] = {
    "random": (133.0, 86.3), "drop_oldest": (139.9, 53.7), "orbbuf": (149.3, 75.6),
    "bruteforce": (863.4, 123.5), "orbslam3": (556.4, 113.7), "adaptslam": (162.8, 68.9)}
LATENCY_METRIC = "local_map_latency_ms"

CLAIMS: tuple[Claim, ...] = (
    Claim("fig2", "Fig. 2: AdaptSLAM vs Random, RMS ATE, avg over sequences (V+VI)",
          "reduction", 0.70, baseline="random"),
    Claim("fig2", "Fig. 2: AdaptSLAM vs DropOldest", "reduction", 0.62, baseline="drop_oldest"),
    Claim("fig2", "Fig. 2: AdaptSLAM vs ORBBuf", "reduction", 0.42, baseline="orbbuf"),
    *(Claim("fig2", f"Fig. 2, {short} cells only: AdaptSLAM vs {name} (paper: its V+VI "
            "average)", "reduction", paper, baseline=base, where=(("mode", mode),),
            breakdown_of="mode")
      for short, mode in (("V", "stereo"), ("VI", "stereo-inertial"))
      for name, base, paper in (("Random", "random", 0.70), ("DropOldest", "drop_oldest", 0.62),
                                ("ORBBuf", "orbbuf", 0.42))),
    Claim("fig3", "Fig. 3: AdaptSLAM ATE increase when l_loc 30 → 10 (V102)", "increase",
          0.067, baseline="adaptslam", where=(("l_loc", 10),), against=(("l_loc", 30),)),
    Claim("fig3", "Fig. 3: at l_loc=10 AdaptSLAM 0.09 m vs Random 0.37 m", "reduction",
          1 - 0.09 / 0.37, baseline="random", where=(("l_loc", 10),)),
    Claim("fig3", "Fig. 3: at l_loc=10 AdaptSLAM 0.09 m vs DropOldest 0.16 m", "reduction",
          1 - 0.09 / 0.16, baseline="drop_oldest", where=(("l_loc", 10),)),
    Claim("fig3", "Fig. 3: at l_loc=10 AdaptSLAM 0.09 m vs ORBBuf 0.12 m", "reduction",
          1 - 0.09 / 0.12, baseline="orbbuf", where=(("l_loc", 10),)),
    Claim("fig4", "Fig. 4a: AdaptSLAM vs ORBBuf, half the keyframes uploaded, V-SLAM",
          "reduction", 0.27, baseline="orbbuf", where=(("mode", "stereo"),),
          metric=GLOBAL_MAP_METRIC, fallback=DEVICE_ATE_METRIC),
    Claim("fig4", "Fig. 4b: AdaptSLAM vs ORBBuf, half the keyframes uploaded, VI-SLAM",
          "reduction", 0.46, baseline="orbbuf", where=(("mode", "stereo-inertial"),),
          metric=GLOBAL_MAP_METRIC, fallback=DEVICE_ATE_METRIC),
    Claim("fig5", "Fig. 5: AdaptSLAM vs ORBBuf at 80 Mbit/s (V102)", "reduction", 0.62,
          baseline="orbbuf", where=(("bandwidth", 80.0),)),
    Claim("fig5", "Fig. 5: AdaptSLAM vs ORBBuf at 40 Mbit/s (V102)", "reduction", 0.78,
          baseline="orbbuf", where=(("bandwidth", 40.0),)),
    Claim("fig6", "Fig. 6: AdaptSLAM vs Random, avg over foot1/3/5", "reduction", 0.65,
          baseline="random"),
    Claim("fig6", "Fig. 6: AdaptSLAM vs DropOldest", "reduction", 0.61, baseline="drop_oldest"),
    Claim("fig6", "Fig. 6: AdaptSLAM vs ORBBuf", "reduction", 0.35, baseline="orbbuf"),
    Claim("table1", "Table I: ORB-SLAM3 / AdaptSLAM local-map latency", "ratio",
          _T1["orbslam3"] / _T1["adaptslam"], policy="orbslam3", baseline="adaptslam",
          metric=LATENCY_METRIC),
    Claim("table1", "Table I: BruteForce / AdaptSLAM local-map latency", "ratio",
          _T1["bruteforce"] / _T1["adaptslam"], policy="bruteforce", baseline="adaptslam",
          metric=LATENCY_METRIC),
    Claim("table1", "Table I: AdaptSLAM / DropOldest local-map latency", "ratio",
          _T1["adaptslam"] / _T1["drop_oldest"], policy="adaptslam", baseline="drop_oldest",
          metric=LATENCY_METRIC),
)
