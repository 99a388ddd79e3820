"""Declarative sweeps reproducing the paper's evaluation (AdaptSLAM, INFOCOM 2023, §VIII).

A `Sweep` is a grid (sequences × modes × local-map sizes × upload constraints × policies ×
trials); `Sweep.expand()` turns it into `RunSpec`s. Every RunSpec has a stable `key` (hash of
everything that determines the run, *not* the sweep name), so a run shared by two sweeps (e.g.
fig2's V102 stereo cell and table1) runs once, and a rerun skips keys already complete in the
results store. `seed` = trial index (0..N-1).

Which policy the sweep varies (`role`):
  local   the policy builds the local map (K_loc, K_fixed bounded by l_loc, l_f); every keyframe
          is uploaded over an unlimited link (paper §VIII-A "local map construction").
  upload  the policy picks the keyframes to upload under the constraint; the local map is
          ORB-SLAM3's default (paper §VIII-A "global map construction").
  both    the policy does both (paper §VIII-B, real network traces).

Bandwidths (fig5) and traces (fig6) are the link's raw capacity in Mbit/s; SLAM may use
`share` of it (`link.share`, DESIGN §5). Our keyframe messages are ~38.5 KB (features, not
images); the device inserted 15 keyframes in the first 200 frames (10 s) of the V102 render
(measured at rev 64365b9; an earlier device made 0.77/s), an upload demand of ≈0.46 Mbit/s —
the paper's keyframes are far larger. BANDWIDTH_SHARE = 0.003 puts that demand at ≈ the
paper's 160 Mbit/s (≈ unconstrained), half of it at 80, a quarter at 40, an eighth at 20 —
the regime of the paper's Fig. 5 — and the 4G pedestrian traces (30–42 Mbit/s mean) at
~20–27 % of it. Re-derive it if the device's keyframe rate changes (the report prints the
uploaded fraction).
Fig. 6 plays at 0.25× real time, where the device inserts ≈ 2.7× as many keyframes (≈ 400 vs
≈ 150 on V102: ORB-SLAM3's keyframe rule inserts whenever local mapping is idle, and it is idle
more often at a quarter of the frame rate; session 5), so at 0.003 the traces gave only 7–10 %
of the demand and the edge received ≈ 10 of 400 keyframes. FIG6_SHARE = 0.003 × 2.7 ≈ 0.008
puts the traces back at the ~20–27 % of the demand this calibration intends.
Where the link is unlimited (fig2/3/4) the share does not
matter (DEFAULT_SHARE 0.01 = the config default). "Unlimited" = a constant 10^6 Mbit/s link.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

KEY_VERSION = 1                     # bump when RunSpec semantics change (invalidates keys)
DEFAULT_TRIALS = 10
DEFAULT_SHARE = 0.01                # share of the raw link capacity SLAM may use (config default)
BANDWIDTH_SHARE = 0.003             # fig5: see the module docstring
FIG6_SHARE = 0.008                  # fig6 at 0.25× real time: see the module docstring
UNLIMITED_MBPS = 1e6
PAPER_SEQUENCES: tuple[str, ...] = ("V101", "V102", "V103", "room1", "room6")
ALL_POLICIES: tuple[str, ...] = ("random", "drop_oldest", "orbbuf", "bruteforce", "orbslam3",
                                 "adaptslam")
BANDWIDTH_POLICIES: tuple[str, ...] = ("random", "drop_oldest", "orbbuf", "adaptslam")
Role = Literal["local", "upload", "both"]
Edge = Literal["none", "inproc", "compose"]


@dataclass(frozen=True)
class ModeSpec:
    """A SLAM mode with its local-map bounds: l_loc keyframes, l_f anchors (paper §VIII-A)."""

    mode: str                       # "stereo" (V-SLAM) | "stereo-inertial" (VI-SLAM)
    l_loc: int
    l_f: int

    @property
    def short(self) -> str:
        return "V" if self.mode == "stereo" else "VI"


STEREO = ModeSpec("stereo", 10, 9)
INERTIAL = ModeSpec("stereo-inertial", 25, 10)


@dataclass(frozen=True)
class Constraint:
    """Upload constraint. kind: unlimited | fraction (upload at most `value` of all keyframes,
    config `upload.kf_fraction`) | bandwidth (constant `value` Mbit/s raw link) | trace (a
    catalogue trace, e.g. foot1, through the testbed)."""

    kind: Literal["unlimited", "fraction", "bandwidth", "trace"]
    value: float | None = None
    trace: str | None = None

    @property
    def label(self) -> str:
        if self.kind == "unlimited":
            return "unlimited"
        if self.kind == "fraction":
            return f"{self.value:g} of keyframes"
        if self.kind == "bandwidth":
            return f"{self.value:g} Mbit/s"
        return str(self.trace)


    @property
    def short(self) -> str:
        """CLI name: unlimited, 0.5 (fraction), 80 (Mbit/s), foot1."""
        if self.kind == "unlimited":
            return "unlimited"
        return str(self.trace) if self.kind == "trace" else f"{self.value:g}"


UNLIMITED = Constraint("unlimited")
# Fig. 6 and its variants: the Ghent 4G pedestrian traces foot1, foot3, foot5
FIG6_TRACES: tuple[Constraint, ...] = tuple(Constraint("trace", trace=t)
                                            for t in ("foot1", "foot3", "foot5"))


@dataclass(frozen=True)
class RunSpec:
    """One device run. `policy` is the compared policy; local_policy/upload_policy what runs."""

    sequence: str
    mode: str
    policy: str
    local_policy: str
    upload_policy: str
    l_loc: int | None               # None: the policy ignores the bound (orbslam3)
    l_f: int | None
    constraint: Constraint
    share: float
    edge: str
    seed: int
    max_frames: int | None = None
    time_scale: float = 1.0         # link.time_scale (compose runs play in real time × this)
    # frames delivered at the camera rate (run.realtime): local mapping gets the time per
    # frame a device has; unpaced runs with the front-end cache play 2–3× faster than real
    # time and starve local mapping (BAs skipped/aborted → divergence on V102)
    realtime: bool = False
    # extra `section.field=value` config overrides (ablations beyond the paper's figures)
    overrides: tuple[str, ...] = ()
    sweep: str = field(default="", compare=False)

    def spec_dict(self, with_seed: bool = True) -> dict[str, object]:
        """Everything that determines the run (not the sweep name). Fields added after
        KEY_VERSION 1 are left out at their default, so earlier keys stay valid."""
        d = asdict(self)
        d.pop("sweep")
        if d["time_scale"] == 1.0:
            d.pop("time_scale")
        if not d["realtime"]:
            d.pop("realtime")
        if not d["overrides"]:
            d.pop("overrides")
        else:
            d["overrides"] = list(d["overrides"])
        if not with_seed:
            d.pop("seed")
        d["key_version"] = KEY_VERSION
        return d

    @property
    def key(self) -> str:
        """Stable run key: 'r' + 16 hex of sha256 over the canonical JSON spec."""
        return "r" + _digest(self.spec_dict())

    @property
    def cell_key(self) -> str:
        """Key of the cell (all trials of the same spec): 'c' + 16 hex, seed excluded."""
        return "c" + _digest(self.spec_dict(with_seed=False))

    @property
    def trace_name(self) -> str:
        """Trace column of the results store: foot1, const-80mbps, unlimited, fraction-0.5."""
        c = self.constraint
        if c.kind == "trace":
            return str(c.trace)
        if c.kind == "bandwidth":
            return f"const-{c.value:g}mbps"
        if c.kind == "fraction":
            return f"fraction-{c.value:g}"
        return "unlimited"

    def describe(self) -> str:
        ll = "" if self.l_loc is None else f" l_loc={self.l_loc} l_f={self.l_f}"
        mf = "" if self.max_frames is None else f" max_frames={self.max_frames}"
        return (f"{self.sequence} {self.mode} {self.policy}{ll} [{self.constraint.label}]"
                f" seed={self.seed}{mf}")


def _digest(d: dict[str, object]) -> str:
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class Sweep:
    """A grid of runs reproducing one figure/table of the paper."""

    name: str
    title: str
    role: Role
    sequences: tuple[str, ...]
    modes: tuple[ModeSpec, ...]
    policies: tuple[str, ...]
    constraints: tuple[Constraint, ...] = (UNLIMITED,)
    l_locs: tuple[int, ...] | None = None       # override ModeSpec.l_loc (fig3)
    edge: Edge = "inproc"
    share: float = DEFAULT_SHARE
    trials: int = DEFAULT_TRIALS
    time_scale: float = 1.0
    realtime: bool = True           # in-process runs paced at the camera rate (RunSpec)
    overrides: tuple[str, ...] = ()  # extra config overrides of every run (ablations)
    notes: str = ""

    @property
    def figure(self) -> str:
        """The paper's figure/table this sweep reproduces, or ablates ("fig6-paced" → "fig6"):
        an ablation is judged on that figure's claims and laid out like it."""
        return self.name.split("-", 1)[0]

    def expand(self, trials: int | None = None, sequences: tuple[str, ...] | None = None,
               policies: tuple[str, ...] | None = None, max_frames: int | None = None,
               edge: str | None = None, constraints: tuple[str, ...] | None = None,
               modes: tuple[str, ...] | None = None,
               l_locs: tuple[int, ...] | None = None) -> list[RunSpec]:
        """All run specs, ordered trial-major (every cell gets trial 0 before any trial 1), so
        a partial sweep covers all cells with few trials first. Duplicate keys removed.
        `modes` restricts the SLAM modes by short name (V, VI) or mode name; `l_locs` the
        local-map sizes of a sweep that varies them (fig3)."""
        n = self.trials if trials is None else trials
        if n < 1:
            raise ValueError(f"sweep {self.name}: trials must be ≥ 1, got {n}")
        seqs = self.sequences if sequences is None else tuple(sequences)
        pols = self.policies if policies is None else tuple(policies)
        unknown = [p for p in pols if p not in ALL_POLICIES]
        if unknown:
            raise ValueError(f"sweep {self.name}: unknown policies {unknown} "
                             f"(known: {', '.join(ALL_POLICIES)})")
        if not seqs or not pols:
            raise ValueError(f"sweep {self.name}: no sequences or policies selected")
        cons = self.constraints
        if constraints:
            cons = tuple(c for c in self.constraints if c.short in constraints)
            if len(cons) != len(set(constraints)):
                raise ValueError(f"sweep {self.name}: constraints {list(constraints)} not all "
                                 f"in {[c.short for c in self.constraints]}")
        mss = self.modes
        if modes:
            mss = tuple(m for m in self.modes if m.short in modes or m.mode in modes)
            known = {n for m in self.modes for n in (m.short, m.mode)}
            if not mss or set(modes) - known:
                raise ValueError(f"sweep {self.name}: modes {list(modes)} not in "
                                 f"{[m.short for m in self.modes]}")
        sizes = self.l_locs
        if l_locs:
            if not self.l_locs or set(l_locs) - set(self.l_locs):
                raise ValueError(f"sweep {self.name}: l_loc {list(l_locs)} not in the sweep's "
                                 f"local-map sizes {list(self.l_locs or ())}")
            sizes = tuple(x for x in self.l_locs if x in l_locs)
        cells = [c for c in self._cells(seqs, pols, max_frames, edge or self.edge, cons, mss,
                                        sizes)]
        out: list[RunSpec] = []
        seen: set[str] = set()
        for trial in range(n):
            for c in cells:
                s = replace(c, seed=trial)
                if s.key not in seen:
                    seen.add(s.key)
                    out.append(s)
        return out

    def _cells(self, seqs: tuple[str, ...], pols: tuple[str, ...], max_frames: int | None,
               edge: str, cons: tuple[Constraint, ...], modes: tuple[ModeSpec, ...],
               l_locs: tuple[int, ...] | None) -> list[RunSpec]:
        cells = []
        for seq in seqs:
            for ms in modes:
                for l_loc in l_locs or (ms.l_loc,):
                    for con in cons:
                        for pol in pols:
                            cells.append(self._spec(seq, ms, l_loc, con, pol, max_frames, edge))
        return cells

    def _spec(self, seq: str, ms: ModeSpec, l_loc: int, con: Constraint, pol: str,
              max_frames: int | None, edge: str) -> RunSpec:
        local = pol if self.role in ("local", "both") else "orbslam3"
        upload = pol if self.role in ("upload", "both") else "orbslam3"
        bounded = local != "orbslam3"
        return RunSpec(sequence=seq, mode=ms.mode, policy=pol, local_policy=local,
                       upload_policy=upload, l_loc=l_loc if bounded else None,
                       l_f=min(ms.l_f, l_loc - 1) if bounded else None, constraint=con,
                       share=self.share, edge=edge, seed=0, max_frames=max_frames,
                       time_scale=self.time_scale, sweep=self.name,
                       realtime=self.realtime and edge != "compose",
                       overrides=self.overrides)


# VI-SLAM with the IMU's white-noise densities (gyro, acc) × k: the calibration files' Kalibr
# densities left our VI less accurate than stereo on every sequence (session 11); filters and
# smoothers commonly inflate them (VINS-Mono's EuRoC config: gyro 0.004 vs Kalibr's 1.7e-4,
# acc 0.08 vs 2.0e-3). Pick k on one policy (`--policies orbslam3`), then run the figure at it.
IMU_NOISE_SCALES: tuple[float, ...] = (3.0, 10.0, 30.0, 100.0, 300.0)


def _fig6_inproc_ablation(name: str, title: str, override: str, notes: str) -> Sweep:
    """fig6-inproc's grid (V102, the three traces, 0.25x, in-process edge) with one override."""
    return Sweep(name, title, "both", ("V102",), (STEREO,), BANDWIDTH_POLICIES,
                 constraints=FIG6_TRACES, edge="inproc", time_scale=0.25, share=FIG6_SHARE,
                 overrides=(override,), notes=notes)


def _imu_noise_ablation(fig: str, k: float) -> Sweep:
    """`fig`'s VI cells with run.imu_noise_scale = k (sweep `<fig>-vi-noise<k>`)."""
    base = {"fig2": ("local", (), "local map bounded, every keyframe uploaded over an "
                     "unlimited link"),
            "fig4": ("upload", (Constraint("fraction", 0.5),), "local map = ORB-SLAM3 "
                     "default; upload policy under upload.kf_fraction=0.5")}[fig]
    role, cons, notes = base
    return Sweep(f"{fig}-vi-noise{k:g}", f"Calibration (not in the paper): {fig}'s VI cells "
                 f"with the IMU white-noise densities × {k:g}", role,  # type: ignore[arg-type]
                 PAPER_SEQUENCES, (INERTIAL,), ALL_POLICIES, constraints=cons or (UNLIMITED,),
                 overrides=(f"run.imu_noise_scale={k:g}",),
                 notes=f"{notes}; gyro/acc noise densities of the calibration × {k:g} "
                 "(bias random walks unchanged)")


SWEEPS: dict[str, Sweep] = {s.name: s for s in (
    Sweep("fig2", "Fig. 2: RMS ATE of 6 local-map policies (V: l_loc=10, l_f=9; VI: 25, 10)",
          "local", PAPER_SEQUENCES, (STEREO, INERTIAL), ALL_POLICIES,
          notes="local map bounded, every keyframe uploaded over an unlimited link"),
    Sweep("fig3", "Fig. 3: RMS ATE vs local-map size l_loc (EuRoC V102, V-SLAM, l_f=9)",
          "local", ("V102",), (STEREO,), ALL_POLICIES, l_locs=(10, 15, 20, 25, 30),
          notes="orbslam3 ignores l_loc (one cell)"),
    Sweep("fig3-anchors", "Ablation (not in the paper): Fig. 3's grid with "
          "selection.anchor_pool=minus-local (K_fixed from K_g,user minus the chosen K_loc)",
          "local", ("V102",), (STEREO,), ("random", "drop_oldest", "orbbuf", "adaptslam"),
          l_locs=(10, 15, 20, 25, 30), overrides=("selection.anchor_pool=minus-local",),
          notes="as fig3 at every l_loc (sessions 23-24 ran l_loc = 10 and 30, the ends of "
          "its rise claim: `--l-locs 10 30`); with the default "
          "pool (K_g,user minus every neighbour of k) a neighbour the policy leaves out of "
          "K_loc can be neither local nor fixed, and "
          "AdaptSLAM's compact K_loc touches few other edge keyframes (V102 seed 3: a quarter "
          "of its BAs fixed nothing, Random's an eighth). This asks whether the narrower pool "
          "is why Random beats AdaptSLAM at l_loc = 10"),
    Sweep("fig4", "Fig. 4: RMS ATE with half of all keyframes uploaded (global map)",
          "upload", PAPER_SEQUENCES, (STEREO, INERTIAL), ALL_POLICIES,
          constraints=(Constraint("fraction", 0.5),),
          notes="local map = ORB-SLAM3 default; upload policy under upload.kf_fraction=0.5"),
    Sweep("fig5", "Fig. 5: RMS ATE vs available bandwidth (EuRoC V102, V-SLAM)",
          "upload", ("V102",), (STEREO,), BANDWIDTH_POLICIES,
          constraints=(UNLIMITED, *(Constraint("bandwidth", b) for b in (160, 80, 40, 20))),
          share=BANDWIDTH_SHARE,
          notes=f"constant link, SLAM share {BANDWIDTH_SHARE}; local map = ORB-SLAM3 default"),
    Sweep("fig6", "Fig. 6: RMS ATE under 4G pedestrian traces (EuRoC V102, testbed)",
          "both", ("V102",), (STEREO,), BANDWIDTH_POLICIES,
          constraints=FIG6_TRACES,
          edge="compose", time_scale=0.25, share=FIG6_SHARE,
          notes="device/netem/edge containers (scripts/run-trace.sh), played at 0.25× real "
          "time with the trace stretched by 4× and its capacity × 0.25 (DESIGN §5) so the "
          "Python device keeps up"),
    Sweep("fig5-horizon", "Ablation (not in the paper): Fig. 5's claim cells with upload "
          "candidates limited to keyframes of the last 10 s",
          "upload", ("V102",), (STEREO,), ("orbbuf", "adaptslam"),
          constraints=(Constraint("bandwidth", 80), Constraint("bandwidth", 40)),
          share=BANDWIDTH_SHARE, overrides=("upload.candidate_horizon_s=10",),
          notes="Problem 2 as written keeps every keyframe not on the edge a candidate; on a "
          "budget below the keyframe rate AdaptSLAM's connected greedy back-fills the oldest "
          "gap and the edge map lags the device (80 Mbit/s: keyframes of 0-44 s of 83.5 s "
          "uploaded). This asks whether a freshness horizon changes the comparison"),
    Sweep("fig4-horizon", "Ablation (not in the paper): Fig. 4's V cells (AdaptSLAM, ORBBuf) "
          "with upload candidates limited to keyframes of the last 10 s",
          "upload", PAPER_SEQUENCES, (STEREO,), ("orbbuf", "adaptslam"),
          constraints=(Constraint("fraction", 0.5),),
          overrides=("upload.candidate_horizon_s=10",),
          notes="as fig4 V; there AdaptSLAM's connected greedy grows the edge map from the "
          "first keyframe and it stops at 46-70 s of 84-144 s (ORBBuf's at 82-138 s), so its "
          "lower edge-map ATE comes with a 45 % higher device ATE (session 25, span-ate). This "
          "asks whether fresh candidates keep the edge-map gain and remove the device loss"),
    Sweep("fig4-vi-noise30-horizon", "Ablation (not in the paper): fig4-vi-noise30 "
          "(AdaptSLAM, ORBBuf) with upload candidates limited to keyframes of the last 10 s",
          "upload", PAPER_SEQUENCES, (INERTIAL,), ("orbbuf", "adaptslam"),
          constraints=(Constraint("fraction", 0.5),),
          overrides=("run.imu_noise_scale=30", "upload.candidate_horizon_s=10"),
          notes="as fig4-vi-noise30 (VI, IMU noise densities x 30) with fig4-horizon's rule"),
    Sweep("fig6-horizon", "Ablation (not in the paper): Fig. 6 with upload candidates "
          "limited to keyframes of the last 10 s",
          "both", ("V102",), (STEREO,), ("orbbuf", "adaptslam"),
          constraints=FIG6_TRACES,
          edge="compose", time_scale=0.25, share=FIG6_SHARE,
          overrides=("upload.candidate_horizon_s=10",),
          notes="as fig6; at 0.25x playback the device makes about 5 keyframes per sequence "
          "second and both AdaptSLAM and ORBBuf, choosing among every keyframe not on the "
          "edge, grow a contiguous chain from the start (edge map ends near 42 s of 84 s); "
          "this asks how they compare when candidates are fresh"),
    Sweep("fig6-inproc", "Ablation (design check): Fig. 6 with the edge and the trace link "
          "in the device's process instead of the containers",
          "both", ("V102",), (STEREO,), BANDWIDTH_POLICIES,
          constraints=FIG6_TRACES,
          edge="inproc", time_scale=0.25, share=FIG6_SHARE,
          notes="as fig6 (0.25x playback, the same trace share and stretch), but the edge runs "
          "in-process behind the in-process trace link (Figs. 2-5's path: no Zenoh, netem or "
          "containers); the device's ORB front end is read from the cache. This asks whether "
          "Fig. 6's errors, 2-10x Fig. 2's on V102, come from the testbed path or from the "
          "policies at this keyframe density"),
    _fig6_inproc_ablation("fig6-inproc-fallback", "Ablation (not in the paper): fig6-inproc with "
          "selection.fixed_fallback (a local map no edge keyframe touches fixes ORB-SLAM3's "
          "covisible keyframes)",
          "selection.fixed_fallback=true",
          "as fig6-inproc; with a 10-40 % upload the anchor pool K_g,user rarely touches "
          "the local map (fig6: 0.9-2.2 fixed keyframes per local BA, against 7-8 with no edge "
          "at all), so a local BA is often held by its oldest local keyframe alone. This asks "
          "whether that starvation is what makes Fig. 6's errors"),
    _fig6_inproc_ablation("fig6-inproc-anchors", "Ablation (not in the paper): fig6-inproc with "
          "selection.anchor_pool=minus-local (K_fixed from K_g,user minus the chosen K_loc, "
          "not minus all of k's neighbours)",
          "selection.anchor_pool=minus-local",
          "as fig6-inproc; the covisible candidate rule makes every neighbour of k a "
          "K_loc candidate, so an edge keyframe next to k that the policy leaves out of K_loc "
          "can be neither local nor fixed. This asks whether letting it be fixed (the "
          "policy's own fixed rule over the wider pool) changes Fig. 6's comparison"),
    _fig6_inproc_ablation("fig6-inproc-horizon", "Ablation (not in the paper): fig6-inproc "
          "with upload candidates limited to keyframes of the last 10 s",
          "upload.candidate_horizon_s=10",
          "as fig6-inproc; Problem 2 gives a keyframe with no edge to the edge map no "
          "gain, so below the keyframe rate AdaptSLAM grows one region from the first keyframe "
          "that trails the device, and V102's thin covisibility cut at 41-46 s (4-19 edges "
          "cross it, 200-370 at 30-38 s) holds it while gaps behind remain: its edge map "
          "ends at 41 s in every in-process run (`adaptslam upload-replay` reproduces it). "
          "This asks whether fresh candidates (fig6-horizon's rule, in-process, like for "
          "like) change Fig. 6"),
    Sweep("fig6-paced", "Ablation (design check): Fig. 6 with local mapping paced to a 1× "
          "device (run.paced_mapping) and Fig. 5's share",
          "both", ("V102",), (STEREO,), BANDWIDTH_POLICIES,
          constraints=FIG6_TRACES,
          edge="compose", time_scale=0.25, share=BANDWIDTH_SHARE,
          overrides=("run.paced_mapping=true",),
          notes="as fig6, but the keyframe rule sees local mapping busy for its wall time × 4, "
          "so the 0.25× device inserts keyframes at the 1× cadence (fig6 makes ≈ 2.7-3× as "
          "many) and the trace share is fig5's 0.003 instead of FIG6_SHARE"),
    Sweep("fig2-degraded", "Sensitivity (not in the paper): Fig. 2 V on degraded renders "
          "(half contrast, 3 grey levels of noise, 10 ms motion blur)",
          "local", ("V102-0-degraded",), (STEREO,), ALL_POLICIES,
          notes="clean renders leave the device about 10x more accurate than the paper's and "
          "the policies within trial noise; this asks whether the ordering appears on harder "
          "images. Needs `adaptslam sequences render V102 --profile degraded`"),
    Sweep("table1", "Table I: local-map construction + optimisation latency (V102, V-SLAM)",
          "local", ("V102",), (STEREO,), ALL_POLICIES,
          notes="same runs as fig2's V102 stereo cells"),
    *(_imu_noise_ablation(fig, k) for fig in ("fig2", "fig4") for k in IMU_NOISE_SCALES),
)}


def get_sweep(name: str) -> Sweep:
    """The sweep called `name` (ValueError listing the known names otherwise)."""
    if name not in SWEEPS:
        raise ValueError(f"unknown sweep {name!r} (known: {', '.join(SWEEPS)})")
    return SWEEPS[name]
