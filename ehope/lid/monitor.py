"""The LID monitor (paper §3.1): one TwoNN estimate d̂ per LiDAR frame.

The monitor sees only what a car sees: the frame's points (and, optionally, embeddings
the detector computed from them). It never reads ground truth.

Pipeline per frame: drop non-finite points → build the feature space (voxel centroids
for ``xyz``/``xyzt``, one embedding per occupied pillar for ``pillar_rp``, caller-given
rows for ``stem``) → optional range-stratified density normalisation → sub-sample to a
fixed budget → TwoNN (``twonn.py``). A frame whose estimate is undefined comes back with
``valid=False`` and a reason; the router sends such frames to the deep path.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from ehope.data.points import newest_sweep
from ehope.errors import ConfigError
from ehope.lid import features as F
from ehope.lid.twonn import TwoNN, TwoNNResult

FEATURE_SPACES = ("xyz", "xyzt", "pillar_rp", "stem")
DENSITY_NORMS = ("none", "range_strata")
ESTIMATORS = ("fit", "mle")


@dataclass
class LIDConfig:
    """Settings of the LID monitor (lower-case keys; saved by ``ehope calibrate``)."""

    # Default chosen by measurement (docs/lid.md): pillar_rp separates simple from complex
    # scenes best on the embedded world; xyz is inverted there (scan-pattern artefact).
    feature_space: str = "pillar_rp"  # xyz | xyzt | pillar_rp | stem (see features.py)
    estimator: str = "fit"  # fit: Facco's linear fit (discarding the top ratios); mle: (N−1)/Σ log μ
    discard_fraction: float = 0.1
    voxel_size: float = 0.2  # metres, de-duplication/voxelisation for xyz and xyzt
    point_budget: int = 6144  # rows kept for xyz/xyzt after voxelisation (KD-tree cost is ~linear)
    embedding_budget: int = 1024  # rows kept for pillar_rp/stem (brute-force cost is quadratic)
    time_speed: float = 10.0  # m/s: time lag (s) × this = the 4th xyzt coordinate in metres
    newest_sweep_only: bool = True  # xyz/pillar_rp: use only the newest sweep of a stacked cloud (xyzt uses all)
    density_norm: str = "none"  # none | range_strata
    range_bands: tuple[float, ...] = (10.0, 20.0, 30.0, 50.0)  # inner band edges, metres
    max_range: float | None = None  # drop points beyond this horizontal range (None: keep all)
    pillar_size: float = 0.5  # metres, pillar_rp grid
    pillar_range: float = 51.2  # metres, half-width of the pillar_rp grid
    rp_dim: int = 32  # pillar_rp embedding width
    rp_seed: int = 0  # seed of the fixed random projection
    intensity_scale: float = 1.0 / 255.0  # brings nuScenes-style intensity (0..255) to 0..1
    seed: int = 0  # sub-sampling seed (fixed: the same frame always gets the same d̂)
    device: str = "cpu"  # torch device of the high-D neighbour search

    def __post_init__(self) -> None:
        self.range_bands = tuple(float(b) for b in self.range_bands)
        checks = [
            (self.feature_space in FEATURE_SPACES, f"feature_space must be one of {FEATURE_SPACES}"),
            (self.density_norm in DENSITY_NORMS, f"density_norm must be one of {DENSITY_NORMS}"),
            (self.estimator in ESTIMATORS, f"estimator must be one of {ESTIMATORS}"),
            (0.0 <= self.discard_fraction < 1.0, "discard_fraction must be in [0, 1)"),
            (self.voxel_size >= 0, "voxel_size must be ≥ 0"),
            (self.point_budget >= 3 and self.embedding_budget >= 3, "budgets must be ≥ 3"),
            (self.pillar_size > 0 and self.pillar_range > 0, "pillar_size and pillar_range must be > 0"),
            (list(self.range_bands) == sorted(self.range_bands), "range_bands must be increasing"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"LIDConfig: {message} (got {self})")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["range_bands"] = list(self.range_bands)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LIDConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"LIDConfig: unknown keys {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class LIDEstimate:
    """d̂ of one frame. ``valid=False`` (d̂ NaN) sends the frame to the deep path."""

    d_hat: float
    valid: bool
    feature_space: str
    n_used: int  # distinct rows TwoNN saw
    reason: str = ""  # why invalid ("" when valid)
    d_mle: float = math.nan
    d_fit: float = math.nan
    n_points: int = 0  # points given
    notes: tuple[str, ...] = field(default_factory=tuple)  # documented fallbacks taken (e.g. NaN points dropped)


class LIDMonitor:
    """TwoNN LID of LiDAR frames in a chosen feature space (paper §3.1)."""

    def __init__(self, config: LIDConfig | None = None):
        self.config = config or LIDConfig()
        c = self.config
        self.twonn = TwoNN(discard_fraction=c.discard_fraction, device=c.device)
        self._rp_weights = F.random_projection_weights(9, c.rp_dim, c.rp_seed)

    def features(self, points: np.ndarray, stem=None, select=None) -> tuple[np.ndarray, np.ndarray | None, str]:
        """(rows, horizontal range of each row or None, feature-space name) of one frame.

        ``select`` (ranges → indices) sub-samples the rows; for ``pillar_rp`` it runs before
        the per-point descriptor so only the kept pillars are embedded.
        """
        c = self.config
        if stem is not None:
            rows = stem.detach().to("cpu", torch.float64).numpy() if isinstance(stem, torch.Tensor) else stem
            return np.asarray(rows, dtype=np.float64), None, "stem"
        if c.feature_space == "stem":
            raise ConfigError("LIDMonitor: feature_space='stem' needs embeddings: call estimate(points, stem=...) "
                              "with the pillar encoder's output, or use feature_space='pillar_rp'")
        if c.feature_space == "pillar_rp":
            emb, ranges = F.pillar_rp_embeddings(points, c.pillar_size, c.pillar_range, self._rp_weights,
                                                 c.intensity_scale, select)
            return emb, ranges, "pillar_rp"
        if c.feature_space == "xyz":
            rows = F.voxel_centroids(points[:, :3], c.voxel_size)
        else:
            rows = F.voxel_centroids(F.xyzt_features(points, c.time_speed), c.voxel_size)
        ranges = np.hypot(rows[:, 0], rows[:, 1])
        if select is not None:
            keep = select(ranges)
            rows, ranges = rows[keep], ranges[keep]
        return rows, ranges, c.feature_space

    def estimate(self, points: np.ndarray, stem=None) -> LIDEstimate:
        """d̂ of one frame from its (N, 5) points, or from ``stem`` embeddings (M, D) if given."""
        c = self.config
        space = "stem" if stem is not None else c.feature_space
        notes: list[str] = []
        if isinstance(points, torch.Tensor):
            points = points.detach().cpu().numpy()
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] < (5 if space == "xyzt" else 3):
            need = "5 columns (x, y, z, intensity, time lag)" if space == "xyzt" else "at least 3 columns"
            return LIDEstimate(math.nan, False, space, 0, f"points must be an (N, K) array with {need}, "
                               f"got shape {points.shape}", n_points=len(points) if points.ndim else 0)
        n_points = len(points)
        if stem is None:
            cols = 5 if space == "xyzt" else 4 if space == "pillar_rp" and points.shape[1] >= 4 else 3
            # A finite sum proves every value finite (one pass); otherwise find the rows.
            with np.errstate(over="ignore"):
                all_finite = bool(np.isfinite(points[:, :cols].sum()))
            if not all_finite:
                finite = np.isfinite(points[:, :cols]).all(axis=1)
                if not finite.all():
                    notes.append(f"dropped {int((~finite).sum())} non-finite points")
                    points = points[finite]
            if space == "pillar_rp" and points.shape[1] < 4:
                points = np.concatenate([points[:, :3], np.zeros((len(points), 1))], axis=1)
            if c.newest_sweep_only and space != "xyzt":
                points = newest_sweep(points)  # d̂ must not depend on how many sweeps were stacked
            if c.max_range is not None:
                points = points[np.hypot(points[:, 0], points[:, 1]) <= c.max_range]
        rng = np.random.default_rng(c.seed)
        budget = c.point_budget if space in ("xyz", "xyzt") else c.embedding_budget

        def select(ranges: np.ndarray | None) -> np.ndarray:
            # Density normalisation, then the fixed budget (both seeded: same frame, same d̂).
            n = len(ranges) if ranges is not None else 0
            keep = np.arange(n)
            if c.density_norm == "range_strata" and ranges is not None:
                per_band = max(1, budget // (len(c.range_bands) + 1))
                keep = F.range_stratified_subsample(ranges, c.range_bands, per_band, rng)
            return keep[F.budget_subsample(len(keep), budget, rng)]

        rows, _ranges, space = self.features(points, stem, select)
        if stem is not None and rows.ndim == 2:
            if c.density_norm == "range_strata":
                notes.append("density normalisation skipped: stem rows carry no positions")
            rows = rows[F.budget_subsample(len(rows), budget, rng)]
        result: TwoNNResult = self.twonn.fit(rows)
        d_hat = result.d_fit if c.estimator == "fit" else result.d_mle
        return LIDEstimate(
            d_hat=float(d_hat) if result.valid else math.nan,
            valid=result.valid,
            feature_space=space,
            n_used=result.n,
            reason=result.reason,
            d_mle=result.d_mle,
            d_fit=result.d_fit,
            n_points=n_points,
            notes=tuple(notes),
        )
