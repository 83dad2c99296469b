"""Localization of the subject and the sweep's start and end points (RUS paper §III-C, §III-D).

:func:`localize_cloud` is the stable entry point that the ``localize`` command and later
stages (composite reconstruction, score) call to (re-)cluster a cloud. It runs, in order:

1. ``voxel``: 5 mm voxel grid in the input's own frame (PCL ``VoxelGrid`` semantics).
2. ``frame``: the output frame. With ``base_T_cloud`` the result is in the robot **base**
   frame (z up). Without it the cloud is taken as a camera cloud (z forward) and the output
   is the **support** frame: z along the normal of the supporting plane (RANSAC), towards
   the camera (:mod:`surfcli.geometry.support_plane`).
3. ``neighbours``: one batched kNN query shared by curvature and region growing.
4. ``curvature``: PCL surface variation per point.
5. ``clusters``: colour-based region growing (:mod:`surfcli.rus.region_growing`).
6. ``support``: clusters lying on the supporting plane, below it or not resting on it, and
   clusters whose size, height or place at the image border no body part or phantom has,
   are marked ineligible, each with its reason (additions to the paper,
   ``LocalizeConfig.exclude_support`` and ``check_plausibility``).
7. ``select``: Eq. 1 (:mod:`surfcli.rus.subject_selection`).
8. ``endpoints``: §III-D on the subject flattened along the output frame's z axis.

Failures: :class:`~surfcli.errors.InputError` (exit 2) for an empty cloud, a cloud without
colour, fewer than 3 distinct positions after the voxel grid (a single point, all points at
one place) or a single colour; :class:`~surfcli.errors.NoAnswerError` (exit 1) when no
cluster reaches the minimum size, no supporting plane is found (for a camera cloud: every
candidate plane faces down or is a wall), or no cluster is a plausible subject (every one is
the support, below it, not resting on it, too large, too small, too tall or mostly on the
image border); the message counts the clusters each rule rejected.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from surfcli.blas import one_blas_thread
from surfcli.errors import InputError, NoAnswerError
from surfcli.runs.clouds import Cloud

FRAMES = ("base", "support")


@dataclass
class LocalizeConfig:
    """Configuration of ``localize``; defaults are the RUS paper's values where it gives one.

    Every field is written to ``RUN_DIR/config/localize.json``; command-line flags override
    them.
    """

    voxel_m: float = 0.005
    """Voxel size of the downsampling grid, m (§III-C: "downsampled with a 5 mm voxel size")."""

    distance_threshold_m: float = 0.05
    """Region growing distance threshold, m (§III-C: "a distance threshold value of 5", no
    unit; read as 5 cm, see docs/localize.md). PCL uses it only to decide which neighbouring
    segments may merge by colour."""

    point_color_threshold: float = 10.0
    """Largest RGB distance (0..255) between neighbouring points while growing (§III-C: 10)."""

    region_color_threshold: float = 10.0
    """Segments whose mean colours differ by less are merged (§III-C: 10)."""

    min_cluster_size: int = 50
    """Smallest cluster, points (not in the paper; the PCL reference runs of
    ../shared/data/pcl use 50). Smaller regions join their nearest neighbour."""

    max_cluster_size: int | None = None
    """Largest cluster, points; None: no limit (PCL's default)."""

    neighbours: int = 30
    """Neighbours examined per point while growing (PCL ``setNumberOfNeighbours`` default)."""

    region_neighbours: int = 100
    """kNN list per point and neighbour list per segment (PCL
    ``setNumberOfRegionNeighbours`` default)."""

    curvature_neighbours: int = 50
    """Neighbourhood of the curvature estimate, points (not in the paper; PCL's region
    growing tutorial estimates normals and curvature with k = 50)."""

    alpha: float = 0.5
    """Weight of the size term of Eq. 1; 1 - alpha weighs curvature (§III-C: 0.5)."""

    curvature_term: str = "sum"
    """Eq. 1's curvature term: "sum" per cluster as the equation states, or "mean" as the
    prose ("highest average curvature") reads."""

    exclude_support: bool = True
    """Select only clusters that rest on the supporting plane and are not part of it (not in
    the paper, whose subject fills the view; where the table or floor dominates, Eq. 1 alone
    picks it). The tests are the support_* fields below."""

    support_distance_m: float = 0.01
    """RANSAC inlier distance of the supporting plane, and the distance within which a
    cluster point counts as lying on it, m."""

    support_fraction: float = 0.5
    """A cluster with at least this share of its points on the supporting plane is part of
    it."""

    split_support: bool = True
    """A cluster that is mostly the supporting plane but carries a large part higher than
    twice ``support_distance_m`` above it is split: the raised part's connected pieces
    (points 2 voxels apart at most) of at least ``min_cluster_size`` points become clusters
    of their own. Region growing chains a subject into the table through shaded skin and
    voxels that mix both colours (light skin on a grey table); not in the paper."""

    support_touch_m: float | None = 0.08
    """The subject rests on the supporting plane (§III-C: "the subject on a relatively flat
    base"): a cluster whose lowest point is higher than this above the plane is not eligible
    (background walls, shelves, a bottle's cap). The lowest point, not a percentile: seen
    from above, most of a resting body is far above the table. None: no such test.
    ``support_touch_fraction`` raises the bound for tall subjects."""

    support_touch_fraction: float = 0.7
    """... or higher than this share of the cluster's own height above the plane. A body
    resting on the plane, seen from above, shows its outline near its widest section: half
    its height for a round or elliptic cross-section seen from far above, a little higher
    from a camera close by (0.61 for a body 20 cm thick whose axis lies 45 cm below the
    camera); a large adult thigh's outline lies 8-9 cm above the table. A shelf, a lamp or
    a bottle's cap has its lowest point near its top (over 0.9 of its height)."""

    support_below_fraction: float = 0.2
    """A cluster with more than this share of its points below the plane (by more than twice
    ``support_distance_m``) lies beyond the support's edge and is not eligible."""

    camera_up: tuple[float, float, float] = (0.0, -1.0, 0.0)
    """Camera clouds only: a direction of the camera frame that is roughly up (OpenCV: -y),
    used to tell the support from a wall (geometry/support_plane.py)."""

    support_max_tilt_deg: float = 30.0
    """Base frame only (gravity known): the supporting plane is the plane with the most
    inliers among those whose normal is within this angle of base +z, i.e. perpendicular to
    gravity (so a wall is never taken for the table)."""

    support_candidates: int = 4
    """Camera clouds only: planes extracted by sequential RANSAC as support candidates
    (geometry/support_plane.py states the rule)."""

    support_min_up_alignment: float = -0.2
    """Camera clouds only: a candidate whose normal (towards the camera) has a smaller
    component along ``camera_up`` faces down the image (a ceiling, or a wall seen by a
    camera that looks down) and cannot be the support."""

    support_up_alignment_sure: float = 0.5
    """Camera clouds only: a candidate that faces the camera but whose normal's component
    along ``camera_up`` is below this (60 deg or more from image up) is a wall in front of
    an upright camera or a table under a camera looking straight down; it is taken for the
    support only within ``support_max_view_distance_m``."""

    support_max_view_distance_m: float = 1.0
    """Camera clouds only: farthest distance from the camera of a support that faces the
    camera (previous field), m. The paper's D435i looks down at the leg from 0.55 m, and
    RGB-D depth noise grows with the square of the distance, so a scan is recorded within
    about 1 m; a wall in a room-scale view is farther."""

    check_plausibility: bool = True
    """Select only clusters whose size and shape fit a human body part or a phantom (the
    subject_* fields below), and that the image border does not cut off. Not in the paper,
    whose subject fills the view of a camera above it; on scenes the pipeline did not make
    (a room, a floor with furniture) Eq. 1 otherwise returns walls or cut-off objects."""

    subject_min_extent_m: float = 0.05
    """Smallest plausible subject: its largest horizontal extent (along the principal axis
    of its footprint on the support), m. 5 cm: below any body part or phantom that an RGB-D
    sweep is planned over (a forearm is about 6 cm wide; the simulated phantoms are 0.2 m
    and more long)."""

    subject_max_extent_m: float | None = 1.2
    """Largest plausible subject extent, m. An adult leg from hip to heel is about 0.9-1.0 m
    and the arm 0.75 m; the simulated leg phantom spans about 0.8 m, the cylinder 0.4 m.
    1.2 m leaves room for a leg with its foot; a room's walls and cabinets (4 m) fail.
    None: no limit."""

    subject_max_height_m: float | None = 0.45
    """Largest plausible height of the subject above the support, m: a supine adult's
    torso is about 0.25-0.3 m thick, a leg or a phantom less than 0.2 m; margin for a
    raised knee. Walls, shelves and standing people fail. None: no limit."""

    subject_max_border_fraction: float | None = 0.15
    """Camera clouds only: a cluster with more than this share of its points in the band
    ``border_band`` along the edge of the field of view is a piece of something the image
    cuts off (its size and shape are unknown) and is not selected. A subject that spans the
    whole view has about 2 × 2 % of its extent per axis in the band, well below 15 %; the
    box cut off by the left edge of ``milk_cartoon_all_small_clorox.pcd`` has 22 %. None:
    no such test."""

    border_band: float = 0.02
    """Width of the image-border band as a share of the field of view (measured on the
    points' normalised image coordinates x/z, y/z, whose 0.2 and 99.8 percentiles are taken
    as the edges, so no intrinsics are needed): 2 % is about 13 pixels of a 640-pixel
    image."""

    endpoint_veil_deg: float | None = None
    """Camera clouds only: subject points whose surface (the plane through their
    ``endpoint_veil_neighbours`` nearest subject points) meets their line of sight at more
    than this incidence angle are left out of the §III-D hull: flying pixels (a depth
    between the two sides of a depth jump) line up along the line of sight from the
    subject's silhouette and would carry the sweep's end points past the subject's ends
    (PCL's ``ShadowPoints`` filter rejects the same points, at |n·v| < 0.1, i.e. 84.3 deg).
    None: the paper's hull of every point."""

    endpoint_veil_neighbours: int = 8
    """Subject points in the local plane fit of ``endpoint_veil_deg``."""

    ransac_iterations: int = 500
    """Plane hypotheses of the RANSAC."""

    seed: int = 0
    """Seed of the RANSAC sampling (the only random step)."""

    def __post_init__(self) -> None:
        checks = [(self.voxel_m > 0, "voxel_m must be > 0"),
                  (self.distance_threshold_m > 0, "distance_threshold_m must be > 0 (at 0 no "
                                                   "point has a neighbour to grow into)"),
                  (self.point_color_threshold >= 0, "point_color_threshold must be >= 0"),
                  (self.region_color_threshold >= 0, "region_color_threshold must be >= 0"),
                  (self.min_cluster_size >= 1, "min_cluster_size must be >= 1"),
                  (self.max_cluster_size is None or self.max_cluster_size >= 1,
                   "max_cluster_size must be >= 1"),
                  (self.neighbours >= 1 and self.region_neighbours >= 1,
                   "neighbour counts must be >= 1"),
                  (self.curvature_neighbours >= 3, "curvature_neighbours must be >= 3"),
                  (0.0 <= self.alpha <= 1.0, "alpha must be in [0, 1]"),
                  (self.curvature_term in ("sum", "mean"),
                   "curvature_term must be 'sum' or 'mean'"),
                  (self.support_distance_m > 0, "support_distance_m must be > 0"),
                  (0.0 < self.support_fraction <= 1.0, "support_fraction must be in (0, 1]"),
                  (self.ransac_iterations >= 1, "ransac_iterations must be >= 1"),
                  (self.support_candidates >= 1, "support_candidates must be >= 1"),
                  (self.subject_min_extent_m >= 0, "subject_min_extent_m must be >= 0"),
                  (0.0 < self.support_touch_fraction <= 1.0,
                   "support_touch_fraction must be in (0, 1]"),
                  (self.subject_max_extent_m is None or
                   self.subject_max_extent_m > self.subject_min_extent_m,
                   "subject_max_extent_m must exceed subject_min_extent_m"),
                  (self.subject_max_height_m is None or self.subject_max_height_m > 0,
                   "subject_max_height_m must be > 0"),
                  (self.subject_max_border_fraction is None or
                   0.0 <= self.subject_max_border_fraction <= 1.0,
                   "subject_max_border_fraction must be in [0, 1]"),
                  (0.0 < self.border_band < 0.5, "border_band must be in (0, 0.5)"),
                  (self.endpoint_veil_deg is None or 0.0 < self.endpoint_veil_deg < 90.0,
                   "endpoint_veil_deg must be in (0, 90) or none"),
                  (self.endpoint_veil_neighbours >= 3,
                   "endpoint_veil_neighbours must be >= 3")]
        for ok, msg in checks:
            if not ok:
                raise InputError(f"localize config: {msg}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ClusterInfo:
    """One row of the per-cluster table (output frame)."""

    label: int
    n_points: int
    curvature_sum: float
    curvature_mean: float
    size_term: float
    """Eq. 1's N_i / Σ N_j (before the weight α)."""
    curvature_term: float
    """Eq. 1's K_i / Σ K_j (before the weight 1 - α)."""
    score: float
    support_fraction: float
    extent_m: float
    """Largest horizontal extent (along the footprint's principal axis), m."""
    height_m: float | None
    """Highest point above the supporting plane, m (None without a plane)."""
    border_fraction: float | None
    """Share of the points in the image-border band (None: not a camera cloud)."""
    eligible: bool
    excluded_because: str | None
    split_from: int | None
    selected: bool
    mean_color: list[int]
    centroid: list[float]
    z_range: list[float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LocalizeResult:
    """What :func:`localize_cloud` found. Arrays over the downsampled cloud have m rows.

    Attributes
    ----------
    frame : {"base", "support"}
        Frame of every position below (module docstring, step 2).
    frame_T_input : (4, 4) float64
        Maps input-cloud coordinates into ``frame``.
    points : (m, 3) float64
        Downsampled cloud in ``frame``.
    colors : (m, 3) uint8
    curvature : (m,) float64
        PCL curvature.
    labels : (m,) int64
        Cluster per point, -1 for points in no cluster.
    subject_label : int
        Label of the selected cluster C*.
    subject_mask : (m,) bool
        ``labels == subject_label``, over the downsampled cloud.
    input_labels : (n,) int64
        Cluster of each point of the cloud as given (its voxel's label; -1 for points in no
        cluster and for non-finite points).
    input_subject_mask : (n,) bool
        Which points of the cloud as given are the subject (e.g. of a composite, §III-E).
    subject : Cloud
        The subject's points in ``frame`` with colours and curvature.
    hull : (k, 2) float64
        2D convex hull (x, y in ``frame``) of the flattened subject, counter-clockwise.
    centroid : (3,) float64
        Centroid of the flattened subject (x, y) at the subject's mean height (z).
    axis : (3,) float64
        Unit principal axis, horizontal (z component 0).
    start, end : (3,) float64
        Sweep start and end: the axis' hull intersections (x, y); z is the subject's highest
        point (the optimiser sets the sweep height, §III-D).
    support_normal : (3,) float64 or None, support_offset : float or None
        The supporting plane in ``frame`` (``n · p + offset = 0``), when found.
    clusters : list of ClusterInfo
        One row per cluster: Eq. 1 terms, geometry, and why it was not selected.
    n_input_points : int
    timings : dict of str to float
        Seconds per step.
    config : LocalizeConfig
    support : dict
        How the supporting plane was chosen: ``rule``, and for a camera cloud the
        ``candidates`` with their weights and why each lost.
    """

    frame: str
    frame_T_input: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    curvature: np.ndarray
    labels: np.ndarray
    subject_label: int
    subject_mask: np.ndarray
    input_labels: np.ndarray
    input_subject_mask: np.ndarray
    subject: Cloud
    hull: np.ndarray
    centroid: np.ndarray
    axis: np.ndarray
    start: np.ndarray
    end: np.ndarray
    support_normal: np.ndarray | None
    support_offset: float | None
    clusters: list[ClusterInfo]
    n_input_points: int
    config: LocalizeConfig
    timings: dict[str, float] = field(default_factory=dict)
    support: dict[str, Any] = field(default_factory=dict)
    endpoint_veil_points: int | None = None

    @property
    def n_clusters(self) -> int:
        return len(self.clusters)

    @property
    def sweep_length(self) -> float:
        return float(np.linalg.norm(self.end[:2] - self.start[:2]))

    def cloud(self) -> Cloud:
        """The downsampled cloud with ``label``, ``curvature`` and ``subject`` attributes."""
        return Cloud(self.points, self.colors, None,
                     {"label": self.labels.astype(np.int32), "curvature": self.curvature,
                      "subject": self.subject_mask.astype(np.int32)})

    def summary(self) -> dict[str, Any]:
        """The JSON-ready result (``localize.json`` body and ``--json`` output)."""
        return {
            "frame": self.frame, "units": "m", "frame_T_input": self.frame_T_input,
            "start": self.start, "end": self.end, "axis": self.axis,
            "centroid": self.centroid, "hull": self.hull,
            "sweep_length_m": round(self.sweep_length, 6),
            "subject_label": self.subject_label,
            "subject_points": int(self.subject_mask.sum()),
            "n_clusters": self.n_clusters, "n_input_points": self.n_input_points,
            "n_downsampled_points": int(len(self.points)),
            "support_plane": None if self.support_normal is None else
            {"normal": self.support_normal, "offset": self.support_offset, **self.support},
            "clusters": [c.to_dict() for c in self.clusters],
            **({} if self.endpoint_veil_points is None else
               {"endpoint_veil_points": self.endpoint_veil_points}),
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
        }


@dataclass
class CheckedCloud:
    """A cloud :func:`check_cloud` accepted, with its voxel grid, for :func:`localize_cloud`
    (which then does not compute the grid again)."""

    cloud: Cloud
    finite: np.ndarray
    voxels: Any
    source: Cloud
    voxel_m: float


def check_cloud(cloud: Cloud, config: LocalizeConfig | None = None) -> CheckedCloud:
    """Raise :class:`~surfcli.errors.InputError` if :func:`localize_cloud` would refuse
    ``cloud`` as bad input (empty, no colour, fewer than 3 distinct positions after the voxel
    grid, a single colour), so that a command can refuse it before it touches the run
    directory. Returns the checked cloud and its voxel grid, which ``localize_cloud`` takes
    in place of the cloud."""
    cfg = config or LocalizeConfig()
    return CheckedCloud(*_checked_voxels(cloud, cfg), cloud, cfg.voxel_m)


def _checked_voxels(cloud: Cloud, cfg: LocalizeConfig):
    """(finite cloud, finite mask over the input, voxel grid) after the input checks."""
    from surfcli.geometry.voxel_grid import voxel_downsample

    n_given = len(cloud)
    finite = np.all(np.isfinite(cloud.points), axis=1)
    if not finite.all():
        cloud = cloud.select(finite)
    if len(cloud) == 0:
        raise InputError("the cloud is empty (no finite point)")
    if cloud.colors is None:
        raise InputError("the cloud has no colour; colour-based region growing (RUS §III-C) "
                         "needs an RGB cloud", hint="give a PLY/PCD with rgb or a capture")
    vox = voxel_downsample(cloud.points, cloud.colors, cfg.voxel_m)
    if len(vox.points) < 3:
        raise InputError(f"the cloud has {len(vox.points)} distinct position(s) after the "
                         f"{cfg.voxel_m * 1000:g} mm voxel grid ({n_given} point(s) given): "
                         "no surface to cluster or support plane to find",
                         hint="give a cloud of the scene, not a single point")
    if (vox.colors == vox.colors[0]).all():  # a single colour
        raise InputError(f"every point of the cloud has the same colour "
                         f"{vox.colors[0].tolist()}; colour-based region growing cannot "
                         "separate anything")
    return cloud, finite, vox


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


@one_blas_thread()
def localize_cloud(cloud: Cloud | CheckedCloud, base_T_cloud: np.ndarray | None = None,
                   config: LocalizeConfig | None = None) -> LocalizeResult:
    """Find the subject cluster and the sweep's start and end points (module docstring).

    Parameters
    ----------
    cloud : Cloud or CheckedCloud
        Coloured points in metres, in the frame of a camera (z forward) or any frame that
        ``base_T_cloud`` maps into the base frame. Non-finite points are dropped. A
        :class:`CheckedCloud` (from :func:`check_cloud` with the same voxel size) brings its
        voxel grid.
    base_T_cloud : (4, 4) float, optional
        Rigid transform of the cloud into the robot base frame (z up). ``None``: the cloud
        comes from a camera and the result is in the support frame.
    config : LocalizeConfig, optional

    Raises
    ------
    InputError
        Empty cloud, no colour, a single colour, a bad transform.
    NoAnswerError
        No cluster of the minimum size, no supporting plane, or no eligible cluster.
    """
    from surfcli.geometry.curvature import surface_variation
    from surfcli.geometry.support_plane import (CAMERA_SUPPORT_RULE, camera_support_plane,
                                                ransac_plane, support_T_cam)
    from surfcli.rus.region_growing import knn_graph, region_growing_rgb
    from surfcli.rus.subject_selection import select_subject
    from surfcli.rus.sweep_endpoints import sweep_endpoints

    cfg = config or LocalizeConfig()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        t = time.perf_counter()
        timings[name] = t - t0
        t0 = t

    checked = cloud if isinstance(cloud, CheckedCloud) and cloud.voxel_m == cfg.voxel_m \
        else None
    if isinstance(cloud, CheckedCloud):
        cloud = cloud.source
    n_given = len(cloud)
    if base_T_cloud is not None:
        from surfcli.runs.jsonio import matrix4

        base_T_cloud = matrix4(base_T_cloud, "base_T_cloud")
    # 1. voxel grid, in the input frame as PCL's would be applied to the capture.
    if checked is not None:
        cloud, finite, vox = checked.cloud, checked.finite, checked.voxels
    else:
        cloud, finite, vox = _checked_voxels(cloud, cfg)
    pts_in, colors = vox.points, vox.colors
    lap("voxel")

    # 2. output frame and supporting plane
    plane = None
    support_info: dict[str, Any] = {}
    if base_T_cloud is not None:
        frame = "base"
        frame_T_input = base_T_cloud
        pts = _apply(frame_T_input, pts_in)
        support_info["rule"] = (
            "gravity known (base frame, z up): the plane with the most inliers among those "
            f"within {cfg.support_max_tilt_deg:g} deg of perpendicular to gravity")
        if len(pts) >= 3:
            try:
                plane = ransac_plane(pts, cfg.support_distance_m, cfg.ransac_iterations,
                                     cfg.seed, up=np.array([0.0, 0.0, 1.0]),
                                     max_tilt_deg=cfg.support_max_tilt_deg)
            except ValueError:
                plane = None
            if plane is not None and plane.inliers.sum() < cfg.min_cluster_size:
                plane = None
        if plane is not None:
            support_info["tilt_deg"] = round(float(np.degrees(np.arccos(
                np.clip(plane.normal[2], -1.0, 1.0)))), 3)
            support_info["n_inliers"] = int(plane.inliers.sum())
    else:
        frame = "support"
        if len(pts_in) < 3:
            raise NoAnswerError(f"only {len(pts_in)} distinct point(s) after the voxel grid: "
                                "no supporting plane to define the output frame")
        cam_plane, cands = camera_support_plane(
            pts_in, cfg.support_distance_m, cfg.ransac_iterations, cfg.seed,
            camera_up=np.asarray(cfg.camera_up, float), candidates=cfg.support_candidates,
            min_up_alignment=cfg.support_min_up_alignment,
            up_alignment_sure=cfg.support_up_alignment_sure,
            max_view_distance_m=cfg.support_max_view_distance_m)
        support_info = {"rule": CAMERA_SUPPORT_RULE,
                        "candidates": [c.to_dict() for c in cands]}
        if cam_plane is None or cam_plane.inliers.sum() < max(cfg.min_cluster_size, 3):
            why = "; ".join(f"plane {i}: {c.rejected_because}" for i, c in enumerate(cands)
                            if c.rejected_because) or "no plane holds 5 % of the points"
            raise NoAnswerError("no supporting plane found in the camera cloud (needed to "
                                f"define its output frame): {why}",
                                hint="pass a capture, whose base_T_cam gives gravity")
        frame_T_input = support_T_cam(cam_plane)
        pts = _apply(frame_T_input, pts_in)
        plane = type(cam_plane)(np.array([0.0, 0.0, 1.0]), 0.0, cam_plane.inliers)
    lap("frame")

    # 3-5. neighbours (positions in the input frame, as PCL's would be), curvature, clusters
    knn = knn_graph(pts_in, max(cfg.region_neighbours, cfg.curvature_neighbours),
                    exact_cuts=(cfg.neighbours, cfg.region_neighbours,
                                cfg.curvature_neighbours))
    lap("neighbours")
    curvature = surface_variation(pts, knn.index, k=min(cfg.curvature_neighbours, knn.k))
    lap("curvature")
    rg = region_growing_rgb(pts, colors, distance_threshold_m=cfg.distance_threshold_m,
                            point_color_threshold=cfg.point_color_threshold,
                            region_color_threshold=cfg.region_color_threshold,
                            min_cluster_size=cfg.min_cluster_size,
                            max_cluster_size=cfg.max_cluster_size,
                            neighbours=cfg.neighbours, region_neighbours=cfg.region_neighbours,
                            knn=knn)
    labels = rg.labels
    lap("clusters")
    if rg.n_clusters == 0:
        raise NoAnswerError(f"no cluster reaches the minimum size of {cfg.min_cluster_size} "
                            f"points ({len(pts)} points after the {cfg.voxel_m * 1000:g} mm "
                            "voxel grid)", hint="lower --min-cluster-size or capture closer")

    # 6. clusters that are the support, lie beyond its edge, or do not rest on it; then
    # clusters whose size, height or place in the image no subject has
    n_clusters = rg.n_clusters
    split_from: dict[int, int] = {}
    if plane is not None and cfg.exclude_support and cfg.split_support:
        labels, split_from = _split_support(labels, n_clusters, pts, knn, plane, cfg)
        n_clusters += len(split_from)
    m = labels >= 0
    n_pts = np.bincount(labels[m], minlength=n_clusters)
    reasons: list[str | None] = [None] * n_clusters
    support_frac = np.zeros(n_clusters)
    height = np.full(n_clusters, np.nan)
    if plane is not None:
        h = plane.signed_distance(pts)
        on_plane = np.abs(h) <= cfg.support_distance_m
        below = h < -2.0 * cfg.support_distance_m
        support_frac = np.bincount(labels[m], weights=on_plane[m].astype(float),
                                   minlength=n_clusters) / np.maximum(n_pts, 1)
        below_frac = np.bincount(labels[m], weights=below[m].astype(float),
                                 minlength=n_clusters) / np.maximum(n_pts, 1)
        low = _group_quantile(labels[m], h[m], n_clusters, 0.0)
        height = np.full(n_clusters, -np.inf)
        np.maximum.at(height, labels[m], h[m])
        if cfg.exclude_support:
            for i in range(n_clusters):
                if support_frac[i] >= cfg.support_fraction:
                    reasons[i] = "support plane"
                elif below_frac[i] > cfg.support_below_fraction:
                    reasons[i] = "below the support"
                elif cfg.support_touch_m is not None and low[i] > max(
                        cfg.support_touch_m, cfg.support_touch_fraction * height[i]):
                    reasons[i] = (f"not resting on the support (lowest point {low[i]:.2f} m "
                                  f"above it > {cfg.support_touch_m:g} m and > "
                                  f"{cfg.support_touch_fraction:g} of its height "
                                  f"{height[i]:.2f} m)")
    extent = _cluster_extents(labels, pts[:, :2], n_clusters)
    border = _border_fraction(pts_in, labels, n_clusters, cfg.border_band) \
        if _is_camera_frame(base_T_cloud) else None
    if cfg.check_plausibility:
        for i in range(n_clusters):
            if reasons[i] is not None:
                continue
            reasons[i] = _implausible(extent[i], height[i], None if border is None else
                                      border[i], cfg)
    eligible = np.array([r is None for r in reasons], bool)
    lap("support")

    # 7. Eq. 1
    sel = select_subject(labels, curvature, cfg.alpha, cfg.curvature_term, eligible)
    if sel.selected < 0:
        raise NoAnswerError(_nothing_plausible(reasons, n_pts, extent))
    subject_mask = labels == sel.selected
    sub_pts = pts[subject_mask]
    lap("select")

    # 8. §III-D (with the line-of-sight veil left out when asked)
    hull_pts, n_veil = sub_pts, None
    if cfg.endpoint_veil_deg is not None and _is_camera_frame(base_T_cloud):
        veil = veil_points(sub_pts, frame_T_input[:3, 3], cfg.endpoint_veil_deg,
                           cfg.endpoint_veil_neighbours)
        n_veil = int(veil.sum())
        if (~veil).sum() >= 3:
            hull_pts = sub_pts[~veil]
    try:
        ep = sweep_endpoints(hull_pts[:, :2])
    except ValueError as exc:
        raise NoAnswerError(f"the subject cluster has no 2D extent ({exc})") from None
    z_top = float(sub_pts[:, 2].max())
    lap("endpoints")

    # Per-cluster table (a few hundred clusters at most after the size rule).
    cnt = np.maximum(n_pts, 1)[:, None]
    mean_col = np.column_stack([np.bincount(labels[m], weights=colors[m, c].astype(float),
                                            minlength=n_clusters) for c in range(3)]) / cnt
    cent = np.column_stack([np.bincount(labels[m], weights=pts[m, c],
                                        minlength=n_clusters) for c in range(3)]) / cnt
    zmin = np.full(n_clusters, np.inf)
    zmax = np.full(n_clusters, -np.inf)
    np.minimum.at(zmin, labels[m], pts[m, 2])
    np.maximum.at(zmax, labels[m], pts[m, 2])
    clusters = [ClusterInfo(label=i, n_points=int(n_pts[i]),
                            curvature_sum=round(float(sel.curvature_sum[i]), 6),
                            curvature_mean=round(float(sel.curvature_mean[i]), 6),
                            size_term=round(float(sel.size_term[i]), 6),
                            curvature_term=round(float(sel.curvature_term[i]), 6),
                            score=round(float(sel.score[i]), 6),
                            support_fraction=round(float(support_frac[i]), 4),
                            extent_m=round(float(extent[i]), 4),
                            height_m=None if not np.isfinite(height[i]) else
                            round(float(height[i]), 4),
                            border_fraction=None if border is None else
                            round(float(border[i]), 4),
                            eligible=bool(eligible[i]), excluded_because=reasons[i],
                            selected=i == sel.selected, split_from=split_from.get(i),
                            mean_color=[int(v) for v in np.rint(mean_col[i])],
                            centroid=[round(float(v), 5) for v in cent[i]],
                            z_range=[round(float(zmin[i]), 5), round(float(zmax[i]), 5)])
                for i in range(n_clusters)]
    subject = Cloud(sub_pts, colors[subject_mask], None,
                    {"curvature": curvature[subject_mask]})
    axis = np.array([ep.axis[0], ep.axis[1], 0.0])
    input_labels = np.full(n_given, -1, np.int64)
    input_labels[np.flatnonzero(finite)] = labels[vox.voxel_of_point]
    return LocalizeResult(
        frame=frame, frame_T_input=frame_T_input, points=pts, colors=colors,
        curvature=curvature, labels=labels, subject_label=sel.selected,
        subject_mask=subject_mask, input_labels=input_labels,
        input_subject_mask=input_labels == sel.selected, subject=subject, hull=ep.hull,
        centroid=np.array([ep.centroid[0], ep.centroid[1], float(sub_pts[:, 2].mean())]),
        axis=axis, start=np.array([ep.start[0], ep.start[1], z_top]),
        end=np.array([ep.end[0], ep.end[1], z_top]),
        support_normal=None if plane is None else plane.normal,
        support_offset=None if plane is None else float(plane.offset),
        clusters=clusters, n_input_points=n_given, config=cfg, timings=timings,
        support=support_info, endpoint_veil_points=n_veil)


def veil_points(pts: np.ndarray, viewpoint: np.ndarray, max_incidence_deg: float,
                k: int = 8) -> np.ndarray:
    """(n,) bool: points whose local surface meets the line of sight from ``viewpoint`` at
    more than ``max_incidence_deg``.

    The surface at a point is the least-squares plane through it and its ``k`` nearest
    neighbours among ``pts`` (the smallest-eigenvalue eigenvector of their covariance); the
    incidence angle is that between the plane's normal and the ray from the viewpoint. A
    row of flying pixels lies along the rays through a silhouette, so its plane contains
    them (incidence near 90 deg), while a surface the sensor resolves faces it (real
    surfaces at such grazing angles are also dropped, as a ``ShadowPoints`` filter does)."""
    from surfcli.geometry.curvature import least_axes
    from surfcli.rus.region_growing import knn_graph

    pts = np.asarray(pts, float)
    n = len(pts)
    out = np.zeros(n, bool)
    if n < 4:
        return out
    idx = knn_graph(pts, min(k + 1, n), exact_cuts=None).index
    normal = least_axes(pts[np.where(idx >= 0, idx, np.arange(n)[:, None])])  # itself first
    ray = pts - np.asarray(viewpoint, float)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    cos_inc = np.abs(np.einsum("ni,ni->n", normal, ray))
    return cos_inc < np.cos(np.radians(max_incidence_deg))


def _is_camera_frame(base_T_cloud: np.ndarray | None) -> bool:
    """Whether the cloud as given is in a camera frame (z forward): a bare camera cloud, or
    a capture frame handed over with its ``base_T_cam``. A base-frame file or a merged
    composite comes with the identity."""
    return base_T_cloud is None or not np.allclose(base_T_cloud, np.eye(4))


def _border_fraction(pts_cam: np.ndarray, labels: np.ndarray, n_clusters: int,
                     band: float) -> np.ndarray | None:
    """(n_clusters,) share of each cluster's points in the band along the edge of the field
    of view, on normalised image coordinates (x/z, y/z); None when the points are not in
    front of a camera (fewer than 95 % with z > 0)."""
    z = pts_cam[:, 2]
    front = z > 1e-6
    if front.mean() < 0.95:
        return None
    uv = pts_cam[front, :2] / z[front, None]
    lo = np.quantile(uv, 0.002, axis=0)
    hi = np.quantile(uv, 0.998, axis=0)
    w = band * (hi - lo)
    near = np.zeros(len(pts_cam), bool)
    near[front] = np.any((uv < lo + w) | (uv > hi - w), axis=1)
    m = labels >= 0
    n = np.bincount(labels[m], minlength=n_clusters)
    return np.bincount(labels[m], weights=near[m].astype(float),
                       minlength=n_clusters) / np.maximum(n, 1)


def _cluster_extents(labels: np.ndarray, xy: np.ndarray, n_clusters: int) -> np.ndarray:
    """(n_clusters,) extent of each cluster's footprint along its principal axis, m (the
    §III-D axis; one small eigenproblem per cluster, never per point)."""
    m = labels >= 0
    order = np.argsort(labels[m], kind="stable")
    lab, pts = labels[m][order], xy[m][order]
    bounds = np.searchsorted(lab, np.arange(n_clusters + 1))
    out = np.zeros(n_clusters)
    for i in range(n_clusters):
        p = pts[bounds[i]:bounds[i + 1]]
        if len(p) < 2:
            continue
        c = p - p.mean(axis=0)
        _, vec = np.linalg.eigh(c.T @ c)
        out[i] = float(np.ptp(c @ vec[:, -1]))
    return out


def _implausible(extent: float, height: float, border: float | None,
                 cfg: LocalizeConfig) -> str | None:
    """Why a cluster cannot be a body part or phantom (LocalizeConfig.subject_*), or None."""
    if cfg.subject_max_extent_m is not None and extent > cfg.subject_max_extent_m:
        return (f"too large for a body part or phantom ({extent:.2f} m across > "
                f"{cfg.subject_max_extent_m:g} m)")
    if extent < cfg.subject_min_extent_m:
        return f"too small ({extent:.3f} m across < {cfg.subject_min_extent_m:g} m)"
    if cfg.subject_max_height_m is not None and np.isfinite(height) and \
            height > cfg.subject_max_height_m:
        return (f"too tall ({height:.2f} m above the support > "
                f"{cfg.subject_max_height_m:g} m)")
    if border is not None and cfg.subject_max_border_fraction is not None and \
            border > cfg.subject_max_border_fraction:
        return (f"mostly on the image border ({border:.0%} of its points within "
                f"{cfg.border_band:.0%} of the edge of the view)")
    return None


def _nothing_plausible(reasons: list[str | None], n_pts: np.ndarray,
                       extent: np.ndarray) -> str:
    """One line: how many clusters each rule rejected, with the largest such cluster's
    numbers, and the largest cluster of all."""
    kinds: dict[str, list[int]] = {}
    for i, r in enumerate(reasons):
        kinds.setdefault((r or "?").split(" (")[0], []).append(i)
    parts = []
    for kind, members in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
        top = max(members, key=lambda i: n_pts[i])
        detail = (reasons[top] or "").partition(" (")[2].rstrip(")")
        parts.append(f"{len(members)} {kind}" +
                     (f" (largest: cluster {top}, {detail})" if detail else ""))
    big = int(np.argmax(n_pts))
    share = n_pts[big] / max(int(n_pts.sum()), 1)
    return (f"no plausible subject among {len(reasons)} clusters: " + ", ".join(parts)
            + f"; the largest, cluster {big} ({share:.0%} of the clustered points, "
            f"{extent[big]:.2f} m across), is the {reasons[big]}"
            if reasons[big] == "support plane" else
            f"no plausible subject among {len(reasons)} clusters: " + ", ".join(parts)
            + f"; the largest, cluster {big} ({share:.0%} of the clustered points, "
            f"{extent[big]:.2f} m across), was rejected as {reasons[big]}")


def _split_support(labels, n_clusters, pts, knn, plane, cfg):
    """``LocalizeConfig.split_support``: new labels for the raised, connected parts of the
    clusters that are mostly the support plane. Returns (labels, {new label: old label})."""
    from surfcli.rus.region_growing_jit import connected_components

    h = plane.signed_distance(pts)
    on_plane = np.abs(h) <= cfg.support_distance_m
    raised = h > 2.0 * cfg.support_distance_m
    m = labels >= 0
    n_pts = np.bincount(labels[m], minlength=n_clusters)
    frac = np.bincount(labels[m], weights=on_plane[m].astype(float),
                       minlength=n_clusters) / np.maximum(n_pts, 1)
    n_raised = np.bincount(labels[m & raised], minlength=n_clusters)
    targets = np.flatnonzero((frac >= cfg.support_fraction) &
                             (n_raised >= cfg.min_cluster_size))
    if targets.size == 0:
        return labels, {}
    cand = np.isin(labels, targets) & raised
    idx = np.flatnonzero(cand)
    nb = knn.index[idx, :min(cfg.neighbours, knn.k)]
    d2 = knn.sqdist[idx, :min(cfg.neighbours, knn.k)].astype(np.float64)
    same = (labels[nb] == labels[idx, None]) & cand[nb] & (d2 <= (2.0 * cfg.voxel_m) ** 2)
    local = np.full(len(pts), -1, np.int64)
    local[idx] = np.arange(len(idx))
    rows = np.repeat(np.arange(len(idx)), nb.shape[1])[same.ravel()]
    cols = local[nb.ravel()[same.ravel()]]
    # components numbered by their lowest candidate, as scipy's csgraph numbers them
    comp = connected_components(len(idx), np.ascontiguousarray(rows, np.int64),
                                np.ascontiguousarray(cols, np.int64))
    sizes = np.bincount(comp)
    labels = labels.copy()
    split_from: dict[int, int] = {}
    # Number new clusters by their lowest point index, as the region growing numbers its own.
    first = np.full(len(sizes), len(idx))
    np.minimum.at(first, comp, np.arange(len(idx)))
    for c in np.argsort(first, kind="stable"):
        if sizes[c] < cfg.min_cluster_size:
            continue
        new = n_clusters + len(split_from)
        members = idx[comp == c]
        split_from[new] = int(labels[members[0]])
        labels[members] = new
    return labels, split_from


def _group_quantile(labels: np.ndarray, values: np.ndarray, n_groups: int,
                    q: float) -> np.ndarray:
    """(n_groups,) q-quantile (lower) of ``values`` per label, vectorised by one sort."""
    order = np.lexsort((values, labels))
    lab, val = labels[order], values[order]
    start = np.searchsorted(lab, np.arange(n_groups))
    stop = np.searchsorted(lab, np.arange(n_groups), side="right")
    idx = start + np.floor(q * np.maximum(stop - start - 1, 0)).astype(np.int64)
    out = np.full(n_groups, np.nan)
    ok = stop > start
    out[ok] = val[idx[ok]]
    return out
