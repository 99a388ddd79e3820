"""PNG plots of runs (matplotlib, Agg backend). Each function writes one file atomically.

Units: positions m, errors m, latency ms, rates Mbit/s, times s (sequence time).
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.metrics import LATENCY_STAGES


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    from adaptslam.paths import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def plot_trajectory(path: Path, p_gt: np.ndarray, p_est_aligned: np.ndarray,
                    title: str = "") -> Path:
    """Top (x-y) and side (x-z) views of ground truth vs SE(3)/Sim(3)-aligned estimate."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, (a, b, la, lb) in zip(axes, ((0, 1, "x", "y"), (0, 2, "x", "z")), strict=True):
        ax.plot(p_gt[:, a], p_gt[:, b], color="0.45", lw=1.5, label="ground truth")
        ax.plot(p_est_aligned[:, a], p_est_aligned[:, b], color="tab:red", lw=1.0,
                label="estimate (aligned)")
        ax.set_xlabel(f"{la} [m]")
        ax.set_ylabel(f"{lb} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "trajectory vs ground truth")
    return _save(fig, path)


def plot_ate_over_time(path: Path, t_s: np.ndarray, err_m: np.ndarray, rmse_m: float) -> Path:
    """Per-pose translation error over sequence time, with the RMS line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(t_s - t_s[0], err_m, lw=0.8, color="tab:blue")
    ax.axhline(rmse_m, color="tab:red", ls="--", lw=1, label=f"RMS ATE {rmse_m:.4f} m")
    ax.set_xlabel("sequence time [s]")
    ax.set_ylabel("translation error [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _stage_order(stages: Sequence[str]) -> list[str]:
    """Table I / DESIGN §8 order first, other stages alphabetically; no derived totals."""
    known = [s for s in LATENCY_STAGES if s in stages]
    return known + sorted(s for s in stages if s not in LATENCY_STAGES
                          and s != "local_map_total")


def _legend(ax: Any, **kw: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, **kw)


def plot_latency_stages(path: Path, stats: Mapping[str, Mapping[str, float]]) -> Path:
    """Bars: mean latency per stage (ms) with ±std whiskers and p95 markers."""
    plt = _plt()
    stages = _stage_order([s for s, st in stats.items() if st.get("n")
                           and s != "local_map_total"])
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(stages) + 2), 3.8))
    x = np.arange(len(stages))
    mean = [stats[s]["mean"] for s in stages]
    std = [stats[s].get("std", 0.0) for s in stages]
    ax.bar(x, mean, yerr=std, capsize=3, color="tab:blue", alpha=0.8, label="mean ± std")
    ax.plot(x, [stats[s].get("p95", np.nan) for s in stages], "k_", ms=14, label="p95")
    ax.set_xticks(x, stages, rotation=30, ha="right")
    ax.set_ylabel("latency [ms]")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_link(path: Path, series: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Link capacity vs use over (wall) time: series keys capacity_up, throughput_up,
    capacity_down, throughput_down (bit/s), budget_D, used_up (bytes/window); missing ones
    are skipped."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    t0 = min((float(t[0]) for t, _ in series.values() if len(t)), default=0.0)
    for ax, d in zip(axes[:2], ("up", "down"), strict=True):
        for key, style, label in ((f"capacity_{d}", "-", "capacity"),
                                  (f"throughput_{d}", "-", "throughput")):
            t, v = series.get(key, (np.zeros(0), np.zeros(0)))
            if len(t):
                ax.step(t - t0, v / 1e6, style, where="post", lw=1.2, label=label)
        ax.set_ylabel(f"{d}link [Mbit/s]")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right")
    ax = axes[2]
    for key, label in (("budget_D", "budget D"), ("used_up", "uploaded")):
        t, v = series.get(key, (np.zeros(0), np.zeros(0)))
        if len(t):
            ax.step(t - t0, v / 1e3, where="post", lw=1.2, label=label)
    ax.set_ylabel("per window [kB]")
    ax.set_xlabel("time since run start [s] (senders' wall clocks)")
    ax.grid(alpha=0.3)
    _legend(ax, loc="upper right")
    return _save(fig, path)


def plot_ate_by_policy(path: Path, groups: Mapping[str, Sequence[float]],
                       title: str = "RMS ATE per policy") -> Path:
    """Box plots of RMS ATE (m) over trials, one box per policy (group label)."""
    plt = _plt()
    labels = [k for k, v in groups.items() if len(v)]
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(labels) + 2), 4))
    if labels:
        ax.boxplot([list(groups[k]) for k in labels], tick_labels=labels, showmeans=True)
        for i, k in enumerate(labels, start=1):
            ax.plot(np.full(len(groups[k]), i), groups[k], ".", color="0.3", ms=4)
    ax.set_ylabel("RMS ATE [m]")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def plot_latency_by_policy(path: Path, rows: Mapping[str, tuple[float, float]],
                           title: str = "local map construction + optimisation") -> Path:
    """Table I layout as bars: policy → (mean ms, std ms)."""
    plt = _plt()
    labels = list(rows)
    fig, ax = plt.subplots(figsize=(max(5, 1.1 * len(labels) + 2), 3.8))
    x = np.arange(len(labels))
    ax.bar(x, [rows[k][0] for k in labels], yerr=[rows[k][1] for k in labels], capsize=4,
           color="tab:green", alpha=0.8)
    ax.set_xticks(x, labels)
    ax.set_ylabel("latency [ms]")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def plot_ate_vs_constraint(path: Path, series: Mapping[str, Mapping[str, Sequence[float]]],
                           order: Sequence[str], title: str, xlabel: str) -> Path:
    """Fig. 5 layout: RMS ATE (m) per constraint (x, categorical in `order`, e.g. unlimited
    → 20 Mbit/s), one line per policy through the trial means, every trial as a dot."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.5, 1.3 * len(order) + 2), 4))
    x = {c: i for i, c in enumerate(order)}
    n = max(len(series), 1)
    for j, (policy, by_c) in enumerate(series.items()):
        off = (j - (n - 1) / 2) * 0.06                 # dodge: dots of policies apart
        cs = [c for c in order if len(by_c.get(c, ()))]
        ax.plot([x[c] + off for c in cs], [float(np.mean(by_c[c])) for c in cs], "-o",
                label=policy, ms=5)
        for c in cs:
            ax.plot(np.full(len(by_c[c]), x[c] + off), by_c[c], ".", color="0.4", ms=3)
    ax.set_xticks(range(len(order)), list(order))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("RMS ATE [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _legend(ax, loc="best")
    return _save(fig, path)
