"""One typed configuration for the whole testbed, loaded from YAML plus `key=value` overrides.

Defaults are the paper's parameters (AdaptSLAM, INFOCOM 2023, §VIII): H = 5, l_thr = 30,
IMU edge weight 500; V-SLAM l_loc = 10, l_f = 9; VI-SLAM l_loc = 25, l_f = 10.
Every value is validated; a bad value raises `ConfigError` naming the dotted field.

Usage:
    cfg = load_config(Path("my.yaml"), overrides=["selection.H=3", "link.share=0.05"])
    cfg.local_map_sizes("stereo-inertial")  # -> (25, 10)
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

Mode = Literal["stereo", "stereo-inertial"]
MODES: tuple[str, ...] = ("stereo", "stereo-inertial")
LOCAL_POLICIES: tuple[str, ...] = (
    "adaptslam", "random", "drop_oldest", "orbbuf", "bruteforce", "orbslam3",
)
BUDGET_SOURCES: tuple[str, ...] = ("oracle", "estimated")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range (names the field)."""


@dataclass
class DataConfig:
    """Data locations. `shared_root` None means $ADAPTSLAM_SHARED or `<project>/../shared`."""

    shared_root: str | None = None


@dataclass
class SelectionConfig:
    """Keyframe selection (paper §VII). Sizes are keyframe counts; weights are unitless."""

    H: int = 5                       # beam width of Alg. 2 while |Λ| ≤ l_thr
    l_thr: int = 30                  # beam → plain greedy threshold of Alg. 2
    imu_weight: float = 500.0        # weight of an IMU edge between consecutive keyframes
    min_covis_weight: int = 15       # covisibility edges below this many shared points ignored
    l_loc_stereo: int = 10           # |K_loc| bound, V-SLAM
    l_f_stereo: int = 9              # |K_fixed| bound, V-SLAM
    l_loc_inertial: int = 25         # |K_loc| bound, VI-SLAM
    l_f_inertial: int = 10           # |K_fixed| bound, VI-SLAM
    reuse: Literal["exact", "approx", "off"] = "exact"   # Alg. 3 variant
    bruteforce_max_combinations: int = 2_000_000
    bruteforce_restrict: bool = True   # Problem 1 over the candidates nearest k within the cap
    # Problem 2: subsets per upload window; above it the candidates nearest the map (restrict)
    bruteforce_upload_max_subsets: int = 4096
    # K_loc candidates: "covisible" = k's pose-graph neighbours (ORB-SLAM3's local window, the
    # authors' code), anchors = K_g,user minus those; "all" = K \ K_g,user (see LocalMapper)
    local_candidates: str = "covisible"
    # ablation (not the paper): a local map whose policy fixed no K_g,user keyframe fixes
    # ORB-SLAM3's covisible keyframes instead, as before the first map download (LocalMapper)
    fixed_fallback: bool = False
    # ablation (not the paper): with local_candidates = "covisible", K_fixed is chosen from
    # K_g,user minus the chosen K_loc ("minus-local": k's neighbours the policy left out of
    # K_loc may be fixed) instead of K_g,user minus all of k's neighbours (LocalMapper)
    anchor_pool: Literal["minus-neighbours", "minus-local"] = "minus-neighbours"
    seed: int = 0                    # seed of the Random policy


@dataclass
class LinkConfig:
    """Uplink/downlink model. Capacities in Mbit/s, times in seconds."""

    up_trace: str = "foot1"
    down_trace: str = "foot1"
    share: float = 0.01              # share of the trace capacity available to SLAM (0, 1]
    time_scale: float = 1.0          # s < 1 slows the sequence and stretches the trace by 1/s
    offset_s: float = 0.0            # start offset into the trace
    delay_ms: float = 20.0           # one-way base delay
    loss: float = 0.0                # random loss probability per packet [0, 1)
    queue_ms: float = 200.0          # droptail queue length, in ms at the current rate


@dataclass
class UploadConfig:
    """Upload window and budget (Problem 2). D = capacity × window_s × share, in bytes."""

    window_s: float = 1.0
    budget: Literal["oracle", "estimated"] = "oracle"
    policy: str = "adaptslam"
    # Fig. 4: upload only this fraction of all keyframe bytes created so far (cumulative, so a
    # keyframe passed over stays a candidate); the link's capacity is then not the limit
    kf_fraction: float | None = None
    # ablation, not the paper: only keyframes made in the last this-many sequence seconds are
    # upload candidates (unset: every keyframe not yet on the edge, Problem 2 as written)
    candidate_horizon_s: float | None = None


@dataclass
class RunConfig:
    """One device run."""

    sequence: str = "euroc-micro"
    mode: Mode = "stereo"
    policy: str = "adaptslam"
    edge: Literal["none", "inproc", "zenoh"] = "none"
    realtime: bool = False
    n_features: int = 1000
    max_frames: int | None = None
    seed: int = 0
    local_mapping_thread: bool = True   # local mapping in its own thread (False: inline)
    local_ba_process: bool = True       # with the thread: GTSAM local BA in a worker process
    frontend_cache: bool = False        # memoise ORB + stereo per frame on disk (sweeps)
    ba_iterations: int = 10              # LM iterations of one local BA
    imu_max_gap_s: float = 0.05          # longer IMU gaps drop the IMU link (counted)
    vi_init_s: float = 1.0               # visual-only this long, then VI initialisation
    # × the calibration yaml's IMU noise densities (gyro, acc; not the random walks) in the
    # preintegration: 1 = the yaml as is (datasheet values, optimistic on a vibrating MAV)
    imu_noise_scale: float = 1.0
    # local mapping fuses each new keyframe's points with its neighbours' (slam.point_fusion;
    # ORB-SLAM3 SearchInNeighbors); False = every keyframe keeps its own points (ablation)
    point_fusion: bool = True
    # slowed playback (link.time_scale s < 1, e.g. Fig. 6's 0.25): local mapping counts as
    # busy for its wall time / s, so keyframes come at the cadence of a device this fast at
    # 1× (ORB-SLAM3 inserts when mapping is idle; at 0.25× it idles 4× as often). Off: as before
    paced_mapping: bool = False


@dataclass
class EdgeMapConfig:
    """Loop-closing parameters of the edge's global map (edge.global_map.MapParams, where each
    is explained and its default measured). Unset (None): MapParams' default. Used by the
    in-process edge (`run.edge = inproc`), so a sweep or an A/B can vary loop checks live
    without a commit; the compose edge service keeps MapParams' defaults."""

    detect_loops: bool | None = None
    loop_min_inliers: int | None = None          # PnP inliers of a loop hypothesis
    loop_min_spread: float | None = None         # share of the image the inliers cover
    loop_guided: bool | None = None              # guided matching of the candidate's window
    loop_window: int | None = None               # keyframes in that window
    loop_min_support_spread: float | None = None  # share of the image the support covers
    loop_depth_tol_px: float | None = None       # disparity agreement tolerance, px
    loop_min_depth_agree: float | None = None    # 0: off
    loop_max_depth_bias_px: float | None = None  # |median disparity bias| bound, px; 0: off
    loop_min_validated: int | None = None        # geometric validation; 0: off
    consistency_window: int | None = None        # queries a second hypothesis may come from

    def overrides(self) -> dict[str, Any]:
        """The fields that are set, by MapParams name."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclass
class ZenohConfig:
    """Zenoh endpoints: data session (through netem) and telemetry session (management net)."""

    data_connect: list[str] = field(default_factory=list)
    data_listen: list[str] = field(default_factory=list)
    mgmt_connect: list[str] = field(default_factory=list)
    mgmt_listen: list[str] = field(default_factory=list)
    device_id: str = "dev0"


@dataclass
class Config:
    """The whole testbed configuration."""

    data: DataConfig = field(default_factory=DataConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    upload: UploadConfig = field(default_factory=UploadConfig)
    run: RunConfig = field(default_factory=RunConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    edge_map: EdgeMapConfig = field(default_factory=EdgeMapConfig)

    def local_map_sizes(self, mode: str) -> tuple[int, int]:
        """(l_loc, l_f) for `mode` ('stereo' or 'stereo-inertial')."""
        s = self.selection
        if mode == "stereo":
            return s.l_loc_stereo, s.l_f_stereo
        if mode == "stereo-inertial":
            return s.l_loc_inertial, s.l_f_inertial
        raise ConfigError(f"run.mode: unknown mode {mode!r}; expected one of {MODES}")

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (for YAML/JSON dumps and the results store)."""
        return dataclasses.asdict(self)


def _check_ranges(cfg: Config) -> None:
    s, lk, up, run = cfg.selection, cfg.link, cfg.upload, cfg.run
    checks: list[tuple[bool, str]] = [
        (s.H >= 1, "selection.H must be ≥ 1"),
        (s.l_thr >= 0, "selection.l_thr must be ≥ 0"),
        (s.imu_weight > 0, "selection.imu_weight must be > 0"),
        (s.min_covis_weight >= 1, "selection.min_covis_weight must be ≥ 1"),
        (s.l_loc_stereo >= 1, "selection.l_loc_stereo must be ≥ 1"),
        (s.l_loc_inertial >= 1, "selection.l_loc_inertial must be ≥ 1"),
        (s.l_f_stereo >= 0, "selection.l_f_stereo must be ≥ 0"),
        (s.l_f_inertial >= 0, "selection.l_f_inertial must be ≥ 0"),
        (s.reuse in ("exact", "approx", "off"), "selection.reuse must be exact|approx|off"),
        (s.bruteforce_max_combinations >= 1, "selection.bruteforce_max_combinations must be ≥ 1"),
        (s.bruteforce_upload_max_subsets >= 2,
         "selection.bruteforce_upload_max_subsets must be ≥ 2"),
        (s.local_candidates in ("covisible", "all"),
         "selection.local_candidates must be 'covisible' or 'all'"),
        (0 < lk.share <= 1, "link.share must be in (0, 1]"),
        (lk.time_scale > 0, "link.time_scale must be > 0"),
        (lk.offset_s >= 0, "link.offset_s must be ≥ 0"),
        (lk.delay_ms >= 0, "link.delay_ms must be ≥ 0"),
        (0 <= lk.loss < 1, "link.loss must be in [0, 1)"),
        (lk.queue_ms > 0, "link.queue_ms must be > 0"),
        (up.window_s > 0, "upload.window_s must be > 0"),
        (up.kf_fraction is None or 0 < up.kf_fraction <= 1,
         "upload.kf_fraction must be in (0, 1] (or unset)"),
        (up.candidate_horizon_s is None or up.candidate_horizon_s > 0,
         "upload.candidate_horizon_s must be > 0 (or unset)"),
        (up.budget in BUDGET_SOURCES, f"upload.budget must be one of {BUDGET_SOURCES}"),
        (up.policy in LOCAL_POLICIES, f"upload.policy must be one of {LOCAL_POLICIES}"),
        (run.mode in MODES, f"run.mode must be one of {MODES}"),
        (run.policy in LOCAL_POLICIES, f"run.policy must be one of {LOCAL_POLICIES}"),
        (run.edge in ("none", "inproc", "zenoh"), "run.edge must be none|inproc|zenoh"),
        (run.n_features >= 100, "run.n_features must be ≥ 100"),
        (run.max_frames is None or run.max_frames >= 1, "run.max_frames must be ≥ 1"),
        (run.ba_iterations >= 1, "run.ba_iterations must be ≥ 1"),
        (run.imu_max_gap_s > 0, "run.imu_max_gap_s must be > 0"),
        (run.imu_noise_scale > 0, "run.imu_noise_scale must be > 0"),
    ]
    for key, val in cfg.edge_map.overrides().items():
        if not isinstance(val, bool) and val < 0:
            checks.append((False, f"edge_map.{key} must be ≥ 0"))
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


def _coerce(value: Any, tp: Any, name: str) -> Any:
    """Check/convert `value` to annotation `tp`; raise ConfigError naming `name`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, name)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{name}: {value!r} is not one of {list(args)}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{name}: expected a list, got {type(value).__name__}")
        return [_coerce(v, args[0], f"{name}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported type {tp}")


def _apply(section: Any, values: dict[str, Any], prefix: str) -> None:
    hints = typing.get_type_hints(type(section))
    for key, val in values.items():
        name = f"{prefix}{key}"
        if key not in hints:
            known = ", ".join(hints)
            raise ConfigError(f"{name}: unknown field (known: {known})")
        cur = getattr(section, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise ConfigError(f"{name}: expected a mapping")
            _apply(cur, val, f"{name}.")
        else:
            setattr(section, key, _coerce(val, hints[key], name))


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse `a.b=value` (value parsed as YAML scalar) into (['a', 'b'], value)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected section.field=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"override {text!r}: empty field name")
    return parts, yaml.safe_load(raw) if raw.strip() else None


def config_from_dict(values: dict[str, Any], overrides: list[str] | None = None) -> Config:
    """Build a validated Config from a nested dict plus dotted overrides."""
    cfg = Config()
    if not isinstance(values, dict):
        raise ConfigError("config: top level must be a mapping")
    _apply(cfg, values, "")
    for text in overrides or []:
        parts, val = parse_override(text)
        nested: dict[str, Any] = {parts[-1]: val}
        for p in reversed(parts[:-1]):
            nested = {p: nested}
        _apply(cfg, nested, "")
    _check_ranges(cfg)
    return cfg


def load_config(path: Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load YAML `path` (optional) and apply overrides; errors name the file and field."""
    values: dict[str, Any] = {}
    if path is not None:
        try:
            loaded = yaml.safe_load(Path(path).read_text())
        except FileNotFoundError as e:
            raise ConfigError(f"{path}: config file not found") from e
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from e
        values = loaded or {}
    try:
        return config_from_dict(values, overrides)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path else str(e)) from None
