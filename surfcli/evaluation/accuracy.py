"""Accuracy and completeness of a reconstruction against a ground-truth mesh.

What is measured (``docs/score.md`` has the definitions and the decisions):

- **Cloud-to-mesh distance** of every reconstructed point (unsigned, to the nearest point of
  the mesh), after an optional ICP alignment, as CloudCompare computes it for Filko et al.
  §5.7: mean, standard deviation, RMS, maximum, and the shares under 0.15, 0.25 and 0.5 mm
  (the columns of their Table 1).
- **Tanks and Temples** (Knapitsch et al. 2017) at a threshold tau: precision = share of
  reconstructed points within tau of the truth; recall = share of the truth (uniform
  samples by area) within tau of the reconstruction; F = 2PR / (P + R). Accuracy and
  completeness are the mean distances of the two directions.
- **Chamfer distance** both ways papers use it: the sum of the two mean (unsquared)
  distances, and the sum of the two mean squared distances; each is labelled.
- **Coverage**: the share of ground-truth area with a reconstructed point within tau (equal
  to the recall by construction: the samples are uniform by area), and the share whose
  sampling density reaches a requirement (Filko §5.4's example: 60 points within 2 mm).

The reconstruction-to-truth direction is exact (Open3D ``RaycastingScene``, Embree BVH); the
truth-to-reconstruction direction uses ``gt_samples`` points drawn uniformly by area.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from surfcli import cores
from surfcli.errors import InputError
from surfcli.geometry.sampling import sample_mesh_uniform, triangle_areas

Mesh = tuple[np.ndarray, np.ndarray]
"""A triangle mesh as ((n, 3) float64 vertices, (m, 3) int triangles)."""


MAX_GT_SAMPLES = 20_000_000
"""Ground-truth samples at most (about 1 GiB with their nearest-neighbour distances): a
bigger request is a typing slip, refused before memory is allocated."""


@dataclass
class EvalConfig:
    """Configuration of ``surfcli eval`` (written to ``config/eval.json``)."""

    tau_m: float = 0.002
    """Threshold of precision, recall, F-score and coverage (m). Tanks and Temples sets tau
    per scene; 2 mm is about the d435i's depth noise at the RUS sweep heights (0.17-0.35 m)
    and Filko's density radius."""
    error_thresholds_m: tuple[float, ...] = (0.00015, 0.00025, 0.0005)
    """Shares of points with an error under each of these (m): Filko et al. Table 1."""
    density_radius_m: float = 0.002
    """Coverage by density: the radius of the required neighbourhood (m) (Filko §5.4: "60
    surface samples in a circular area with radius of 2 mm")."""
    density_min_points: int = 60
    """Coverage by density: reconstructed points required within ``density_radius_m``."""
    density_voxel_m: float | None = None
    """The voxel of a voxel-fused cloud (``nbv/final.ply``: 1 mm). Such a cloud has at most
    about pi r^2 / voxel^2 points within r (12.6 at 2 mm and 1 mm voxels), so Filko's 60,
    stated for raw recordings, is never met and the density coverage would read 0. With a
    voxel the requirement becomes the smaller of ``density_min_points`` and
    ``density_fill`` of that full count (``density_requirement``). None: the cloud is
    raw."""
    density_fill: float = 0.5
    """Share of a fully sampled neighbourhood's voxels required with ``density_voxel_m``
    (not in the paper: half the voxels of the 2 mm disc tells a surface sampled at the fused
    resolution from a hole or a grazing streak, whose discs are at most half full)."""
    gt_samples: int = 100_000
    """Ground-truth samples, uniform by area, for completeness, recall and coverage; the
    standard error of a share is <= 0.5/sqrt(n) = 0.16 percentage points."""
    crop: bool = True
    """With other scene meshes given: evaluate only the reconstructed points whose nearest
    scene mesh is the target (the table and occluders are not errors of the subject)."""
    icp: bool = False
    """Align the reconstruction to the truth by point-to-plane ICP first (as CloudCompare's
    alignment before Filko's Table 1)."""
    icp_max_distance_m: float = 0.005
    """ICP correspondence distance (m)."""
    icp_max_iterations: int = 50
    """ICP iterations."""
    icp_reference: str = "scene"
    """What ICP aligns to. ``scene`` (default): first to the whole reference near the cloud
    (the target and the other scene meshes: wound and skin, as Filko aligned each model to
    the phantom's reference model in CloudCompare), windows ``icp_max_distance_m`` then
    1 mm, then crop and a fine ICP to the target. ``target``: crop first and align to the
    target alone; with a few mm of offset the crop takes skin by a wound's rim for wound
    and the ICP then pulls the wound onto it (on an NBV run of the pressure ulcer 0.111 mm
    against 0.066 mm after the whole-reference alignment)."""
    seed: int = 0
    """Seed of the ground-truth sampling."""

    def __post_init__(self) -> None:
        self.error_thresholds_m = tuple(float(t) for t in self.error_thresholds_m)
        for name in ("tau_m", "density_radius_m", "icp_max_distance_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.icp_reference not in ("scene", "target"):
            raise InputError(f"icp_reference must be scene or target, got "
                             f"{self.icp_reference!r}")
        if self.density_voxel_m is not None and not self.density_voxel_m > 0:
            raise InputError(f"density_voxel_m must be > 0, got {self.density_voxel_m}")
        if not 0 < self.density_fill <= 1:
            raise InputError(f"density_fill must be in (0, 1], got {self.density_fill}")
        if self.density_min_points < 1 or self.gt_samples < 1 or self.icp_max_iterations < 1:
            raise InputError("density_min_points, gt_samples and icp_max_iterations must be "
                             ">= 1")
        if self.gt_samples > MAX_GT_SAMPLES:  # refused before the samples are allocated
            raise InputError(f"gt_samples {self.gt_samples:,} would need "
                             f"{self.gt_samples * 48 / 2**30:,.1f} GiB for the samples and "
                             f"their distances; at most {MAX_GT_SAMPLES:,}",
                             hint="1e5 (the default) resolves coverage to 0.3 %")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["error_thresholds_m"] = list(self.error_thresholds_m)
        return d

    def density_requirement(self) -> int:
        """Points required within ``density_radius_m`` for a sample to count as dense."""
        n = int(self.density_min_points)
        if self.density_voxel_m is None:
            return n
        full = np.pi * self.density_radius_m ** 2 / self.density_voxel_m ** 2
        return max(1, min(n, int(np.ceil(self.density_fill * full))))


@dataclass
class EvalResult:
    """Distances both ways and the measures built from them.

    Attributes
    ----------
    points : (n, 3) float64
        The evaluated reconstruction (cropped, and aligned when ICP ran).
    distances : (n,) float64
        Each point's distance to the ground-truth mesh (m).
    n_input, n_cropped : int
        Points given, and points left out because another scene mesh is nearer.
    gt_points : (m, 3) float64
        Uniform ground-truth samples.
    gt_distances : (m,) float64
        Each sample's distance to the nearest reconstructed point (m).
    gt_dense : (m,) bool
        Samples with ``density_min_points`` reconstructed points within ``density_radius_m``.
    gt_area : float
        Ground-truth area (m^2).
    transform : (4, 4) float64
        Applied to the reconstruction before measuring (identity without ICP).
    icp_fitness, icp_rmse : float or None
    config : EvalConfig
    reference_transform : (4, 4) float64
        The whole-reference part of ``transform`` (``icp_reference = scene``; identity
        otherwise): ``transform = fine @ reference_transform``.
    """

    points: np.ndarray
    distances: np.ndarray
    n_input: int
    n_cropped: int
    gt_points: np.ndarray
    gt_distances: np.ndarray
    gt_dense: np.ndarray
    gt_area: float
    transform: np.ndarray
    icp_fitness: float | None = None
    icp_rmse: float | None = None
    config: EvalConfig = field(default_factory=EvalConfig)
    reference_transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    # -- measures -------------------------------------------------------------------------
    def error_stats(self) -> dict[str, Any]:
        d = self.distances
        return {"mean_m": float(d.mean()), "std_m": float(d.std()),
                "rms_m": float(np.sqrt(np.mean(d * d))), "max_m": float(d.max()),
                "median_m": float(np.median(d)),
                "share_under": {f"{t * 1000:g}mm": float(np.mean(d < t))
                                for t in self.config.error_thresholds_m}}

    @property
    def precision(self) -> float:
        return float(np.mean(self.distances < self.config.tau_m))

    @property
    def recall(self) -> float:
        return float(np.mean(self.gt_distances < self.config.tau_m))

    @property
    def fscore(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    @property
    def accuracy_mean(self) -> float:
        return float(self.distances.mean())

    @property
    def completeness_mean(self) -> float:
        return float(self.gt_distances.mean())

    @property
    def chamfer_mean(self) -> float:
        """Sum of the two mean unsquared distances (m)."""
        return self.accuracy_mean + self.completeness_mean

    @property
    def chamfer_mean_squared(self) -> float:
        """Sum of the two mean squared distances (m^2)."""
        return float(np.mean(self.distances ** 2) + np.mean(self.gt_distances ** 2))

    @property
    def coverage_tau(self) -> float:
        return self.recall

    @property
    def coverage_density(self) -> float:
        return float(np.mean(self.gt_dense))

    def summary(self) -> dict[str, Any]:
        """The JSON body of ``eval/<name>.json`` (without the schema header)."""
        cfg = self.config
        return {
            "points": {"input": self.n_input, "evaluated": int(len(self.points)),
                       "cropped": self.n_cropped},
            "cloud_to_mesh": self.error_stats(),
            "tau_m": cfg.tau_m,
            "accuracy_mean_m": self.accuracy_mean,
            "completeness_mean_m": self.completeness_mean,
            "precision": self.precision, "recall": self.recall, "fscore": self.fscore,
            "chamfer": {
                "sum_of_means_m": self.chamfer_mean,
                "sum_of_mean_squares_m2": self.chamfer_mean_squared,
                "note": "sum_of_means = mean(d_rec->gt) + mean(d_gt->rec); "
                        "sum_of_mean_squares = mean(d_rec->gt^2) + mean(d_gt->rec^2); "
                        "rec->gt is point-to-mesh, gt->rec is sample-to-nearest-point"},
            "coverage": {"within_tau": self.coverage_tau,
                         "density": self.coverage_density,
                         "density_requirement": f"{cfg.density_requirement()} points "
                                                f"within {cfg.density_radius_m * 1000:g} mm"
                                                + ("" if cfg.density_voxel_m is None else
                                                   f" ({cfg.density_min_points} scaled to "
                                                   f"the {cfg.density_voxel_m * 1000:g} mm "
                                                   f"voxels of the fused cloud)"),
                         "gt_area_m2": self.gt_area, "gt_samples": int(len(self.gt_points))},
            "icp": {"applied": cfg.icp, "transform": self.transform,
                    "reference": cfg.icp_reference if cfg.icp else None,
                    "reference_transform": self.reference_transform,
                    "fitness": self.icp_fitness, "inlier_rmse_m": self.icp_rmse},
            "config": cfg.to_dict(),
        }


def _check_mesh(mesh: Mesh, what: str) -> Mesh:
    v = np.asarray(mesh[0], dtype=np.float64)
    t = np.asarray(mesh[1], dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise InputError(f"{what}: not a triangle mesh (vertices (n, 3), triangles (m, 3))")
    if t.min() < 0 or t.max() >= len(v):
        raise InputError(f"{what}: triangle indices out of range")
    return v, t


def merge_meshes(meshes: Sequence[Mesh]) -> Mesh:
    """One mesh from several (vertices stacked, triangle indices offset)."""
    vs, ts, off = [], [], 0
    for v, t in meshes:
        vs.append(np.asarray(v, dtype=np.float64))
        ts.append(np.asarray(t, dtype=np.int64) + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(ts)


def spatial_order(points: np.ndarray, cells: int = 50) -> np.ndarray:
    """A permutation that visits ``points`` cell by cell of a coarse grid: nearby queries
    then traverse the same BVH nodes, 3-4x faster for Embree closest-point queries."""
    lo = points.min(axis=0)
    cell = max(float(np.max(points.max(axis=0) - lo)) / cells, 1e-9)
    q = np.floor((points - lo) / cell).astype(np.int64)
    key = (q[:, 0] * (cells + 1) + q[:, 1]) * (cells + 1) + q[:, 2]
    return np.argsort(key, kind="stable")


def point_to_mesh(points: np.ndarray, target: Mesh,
                  others: Sequence[Mesh] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance (m) of each point to the ``target`` mesh, and whether the target is
    the nearest of ``[target, *others]``.

    Returns
    -------
    distances : (n,) float64
        Distance to the target; for points nearer another mesh, the distance to that mesh.
    nearest_is_target : (n,) bool
    """
    import open3d as o3d

    order = spatial_order(points)
    q = o3d.core.Tensor(np.ascontiguousarray(points[order], dtype=np.float32))
    scene = o3d.t.geometry.RaycastingScene()
    ids = []
    for v, t in [target, *others]:
        ids.append(scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                       o3d.core.Tensor(t.astype(np.uint32))))
    dist = np.empty(len(points))
    is_target = np.ones(len(points), bool)
    if not others:
        dist[order] = scene.compute_distance(q).numpy()
        return dist, is_target
    ans = scene.compute_closest_points(q)
    closest = ans["points"].numpy().astype(np.float64)
    dist[order] = np.linalg.norm(closest - points[order], axis=1)
    is_target[order] = ans["geometry_ids"].numpy() == ids[0]
    return dist, is_target


def icp_align(points: np.ndarray, gt_points: np.ndarray, gt_normals: np.ndarray,
              max_distance: float, max_iterations: int) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of ``points`` onto oriented ground-truth samples; returns the
    (4, 4) transform, the fitness (share of points with a correspondence) and the inlier
    RMSE (m)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt_points))
    dst.normals = o3d.utility.Vector3dVector(gt_normals)
    res = reg.registration_icp(src, dst, max_distance, np.eye(4),
                               reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=max_iterations))
    return np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)


def reference_samples(points: np.ndarray, meshes: Sequence[Mesh], margin_m: float = 0.01,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Oriented samples (0.5 mm apart on average, 50k-400k) of the union of ``meshes``
    within ``margin_m`` of the bounding box of ``points``: the reference the whole-scene
    alignment uses."""
    v, t = merge_meshes(list(meshes))
    P = np.asarray(points, float)
    lo, hi = P.min(0) - margin_m, P.max(0) + margin_m
    area = float(np.prod(hi[:2] - lo[:2])) + 1e-9
    n = int(np.clip(area / (0.0005 ** 2), 50_000, 400_000))
    S, tri = sample_mesh_uniform(v, t, 4 * n, seed=seed)
    keep = np.all((S >= lo) & (S <= hi), axis=1)
    S, tri = S[keep], tri[keep]
    nrm = np.cross(v[t[tri, 1]] - v[t[tri, 0]], v[t[tri, 2]] - v[t[tri, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    return S, nrm


def align_to_reference(points: np.ndarray, meshes: Sequence[Mesh],
                       windows_m: Sequence[float] = (0.005, 0.001), margin_m: float = 0.01,
                       seed: int = 0, max_iterations: int = 50) -> np.ndarray:
    """(4, 4) transform that moves ``points`` onto the union of ``meshes`` (the whole
    reference: target and surroundings) by point-to-plane ICP with shrinking windows."""
    P = np.asarray(points, float)
    S, nrm = reference_samples(P, meshes, margin_m, seed)
    T = np.eye(4)
    Q = P.copy()
    if not len(S):
        return T
    for w in windows_m:
        D, _, _ = icp_align(Q, S, nrm, float(w), max_iterations)
        Q = Q @ D[:3, :3].T + D[:3, 3]
        T = D @ T
    return T


def evaluate_cloud(points: np.ndarray, target: Mesh, others: Sequence[Mesh] = (),
                   config: EvalConfig | None = None) -> EvalResult:
    """Compare a reconstruction with a ground-truth mesh.

    Parameters
    ----------
    points : (n, 3) float
        The reconstruction, in the frame of the meshes (metres).
    target : Mesh
        The ground-truth surface (the subject, or the wound).
    others : sequence of Mesh
        The scene's other meshes, for cropping (``config.crop``).
    config : EvalConfig

    Raises
    ------
    InputError
        No point, a mesh without area, or no point nearer the target than the other meshes.
    """
    from scipy.spatial import cKDTree

    cfg = config or EvalConfig()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    points = points[np.all(np.isfinite(points), axis=1)]
    n_input = len(points)
    if n_input == 0:
        raise InputError("reconstruction has no points")
    target = _check_mesh(target, "ground truth")
    others = [_check_mesh(m, "scene mesh") for m in others] if cfg.crop else []
    areas = triangle_areas(*target)
    gt_area = float(areas.sum())
    if not gt_area > 0:
        raise InputError("ground-truth mesh has zero area")

    reference = np.eye(4)
    if cfg.icp and cfg.icp_reference == "scene":
        # the whole reference first: the crop below then sees the cloud where it belongs
        reference = align_to_reference(points, [target, *others],
                                       (cfg.icp_max_distance_m, 0.001), seed=cfg.seed,
                                       max_iterations=cfg.icp_max_iterations)
        points = points @ reference[:3, :3].T + reference[:3, 3]
    dist, is_target = point_to_mesh(points, target, others)
    n_cropped = int((~is_target).sum())
    if n_cropped:
        points, dist = points[is_target], dist[is_target]
    if len(points) == 0:
        raise InputError("no reconstructed point is nearer the ground truth than the other "
                         "scene meshes", hint="is the reconstruction in the scene's frame?")

    gt_points, tri = sample_mesh_uniform(*target, cfg.gt_samples, seed=cfg.seed)
    # Visit the samples in spatial order: the k-NN queries below then reuse cached tree
    # nodes (2-3x faster); shares and means do not depend on the order.
    o = spatial_order(gt_points)
    gt_points, tri = gt_points[o], tri[o]
    transform, fitness, rmse = np.eye(4), None, None
    if cfg.icp:
        v, t = target
        n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        transform, fitness, rmse = icp_align(points, gt_points, n[tri],
                                             cfg.icp_max_distance_m, cfg.icp_max_iterations)
        points = points @ transform[:3, :3].T + transform[:3, 3]
        dist, _ = point_to_mesh(points, target)
        transform = transform @ reference

    # Truth -> reconstruction: one bounded k-NN query gives both the nearest distance and the
    # density test (the k-th neighbour within the radius); samples with no point within the
    # radius get their nearest distance from a second, unbounded query.
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    need = cfg.density_requirement()
    k = min(need, len(points))
    d, _ = tree.query(gt_points, k=k, distance_upper_bound=cfg.density_radius_m,
                      workers=cores.scipy_workers())
    d = d.reshape(len(gt_points), k)
    gt_dist = d[:, 0].copy()
    far = ~np.isfinite(gt_dist)
    if far.any():
        gt_dist[far], _ = tree.query(gt_points[far], k=1, workers=cores.scipy_workers())
    dense = np.isfinite(d[:, -1]) if len(points) >= need \
        else np.zeros(len(gt_points), bool)
    return EvalResult(points=points, distances=dist, n_input=n_input, n_cropped=n_cropped,
                      gt_points=gt_points, gt_distances=gt_dist, gt_dense=dense,
                      gt_area=gt_area, transform=transform, icp_fitness=fitness,
                      icp_rmse=rmse, config=cfg, reference_transform=reference)
