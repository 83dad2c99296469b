"""The two voxel clouds of a recording and the FPFH features of the coarse one (Filko §5.2).

"Two subsampled point clouds by using voxel filtering, one fine with a voxel size of 2 mm and
the other coarse with 20 mm voxel size. For the coarse point cloud FPFH descriptors are also
created." The paper is silent on the normal and FPFH neighbourhoods; the radii here are
Open3D's registration-tutorial choices (normals within 2 voxels, FPFH within 5 voxels).

Normals: a cloud without normals gets them (PCA of the neighbourhood) and they are turned
towards the recording's viewpoint when it is known (the camera centre of a frame); for a file
without one they point away from the cloud's centroid, which moves with the cloud, so a
moved copy of a scan gets the same features. Existing normals are kept.

Support plane: when one plane (the table or bed) holds more than 30% of the fine points, the
coarse cloud is built from what remains and the starts of the ICP are judged on the fine cloud
without it (``PreparedCloud.fine_subject``): a large plane scores alike wherever it slides.
The ICP steps keep it (``FeatureConfig.support_plane_in_icp``): it fixes height and tilt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores
from surfcli.cores import open3d_one_thread
from surfcli.errors import InputError
from surfcli.runs.clouds import Cloud


@dataclass
class FeatureConfig:
    """Voxel clouds and features of each recording (Filko §5.2)."""

    fine_voxel_m: float = 0.002
    """Fine voxel cloud, for ICP (Filko §5.2: 2 mm)."""
    coarse_voxel_m: float = 0.020
    """Coarse voxel cloud, for FPFH and RANSAC (Filko §5.2: 20 mm)."""
    normal_radius_voxels: float = 2.0
    """Normals from neighbours within this many voxels (paper silent; Open3D tutorial)."""
    normal_max_nn: int = 30
    """At most this many neighbours per normal."""
    fpfh_radius_voxels: float = 5.0
    """FPFH neighbourhood in coarse voxels (paper silent; Open3D tutorial)."""
    fpfh_max_nn: int = 100
    """At most this many neighbours per FPFH descriptor."""
    drop_support_plane: bool = True
    """Drop the dominant plane (the table or bed the subject lies on) before alignment when
    it holds more than ``support_plane_share`` of the fine points. Paper silent: a large plane
    lets ICP slide along it at equal fitness, so the small subject cannot pin the pose."""
    support_plane_share: float = 0.3
    """Share of fine points a plane needs to count as the support."""
    support_plane_in_icp: bool = True
    """Keep the support plane in the fine cloud the ICP steps use, and drop it only from the
    coarse cloud (FPFH, RANSAC) and from the judging of the starts. The plane pins three
    degrees of freedom (height and two tilts) with many points; without it, a subject that
    is nearly symmetric (a leg: a cylinder whose roll the table fixes) lets ICP keep the
    prior's error in the free directions (docs/registration.md, "What limited accuracy").
    False restores dropping it everywhere."""
    support_plane_icp_voxel_m: float = 0.010
    """The support plane enters the ICP thinned to this voxel (paper silent). At the fine
    voxel a table holds ten times the subject's points and, on a subject that constrains a
    direction only weakly (box tops seen from above), made point-to-plane ICP slide by
    centimetres along the table; thinned, it still fixes height and tilt."""
    support_plane_distance_m: float = 0.004
    """Plane inlier distance, metres."""

    def check(self) -> "FeatureConfig":
        if not (0 < self.fine_voxel_m < self.coarse_voxel_m):
            raise InputError(f"need 0 < fine voxel ({self.fine_voxel_m} m) < coarse voxel "
                             f"({self.coarse_voxel_m} m)")
        return self


@dataclass
class PreparedCloud:
    """A recording ready for alignment (Open3D legacy clouds, in the common frame W).

    Attributes
    ----------
    fine, coarse : open3d.geometry.PointCloud
        Voxel clouds with unit normals (and colours when the input had them).
    fpfh : open3d.pipelines.registration.Feature
        (33, n_coarse) FPFH descriptors of ``coarse``.
    n_input : int
        Points of the input cloud.
    """

    fine: object
    coarse: object
    fpfh: object
    n_input: int
    subject: object = None
    """The fine cloud without the support plane (the same object as ``fine`` when no plane
    was dropped); RANSAC's start is judged on it, the ICP steps run on ``fine``."""
    sample: object = None
    """The input's own points thinned by their order (every k-th, ``_ordered_sample``),
    with normals, support plane included: the cloud of the last ICP steps (``pairwise``,
    "Polish"). Unlike a voxel grid it does not depend on where the cloud lies, so a moved
    copy of a scan keeps the same points. None (fewer than 10 points) falls back to
    ``fine``."""

    @property
    def polish(self):
        return self.fine if self.sample is None else self.sample

    @property
    def fine_subject(self):
        return self.fine if self.subject is None else self.subject


def to_o3d(cloud: Cloud):
    """A legacy ``open3d.geometry.PointCloud`` with points, colours (0..1) and normals."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    if cloud.colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)
    if cloud.normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(cloud.normals)
    return pcd


def _normals(pcd, radius: float, max_nn: int, viewpoint) -> None:
    import open3d as o3d

    if not pcd.has_normals():
        radius = _sparse_radius(np.asarray(pcd.points), radius)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
        n = np.asarray(pcd.normals)
        p = np.asarray(pcd.points)
        ref = (np.asarray(viewpoint, float) - p) if viewpoint is not None else \
            (p - p.mean(axis=0))
        flip = np.einsum("ij,ij->i", n, ref) < 0
        n[flip] *= -1.0
        pcd.normals = o3d.utility.Vector3dVector(n)
    else:
        pcd.normalize_normals()


def _sparse_radius(points: np.ndarray, radius: float, k: int = 6, factor: float = 1.25,
                   sample: int = 2000) -> float:
    """``radius``, or on a cloud sparser than it (the median distance to the ``k``-th
    neighbour beyond it) ``factor`` x that distance, so a normal has neighbours to come
    from. A surface sampled at the fine voxel has its 6th neighbour at about 1.4 voxels,
    inside the configured 2 voxels, and keeps it; a scan 5 mm apart (PCL's bunny, 397
    points) would otherwise get its normals from one neighbour, i.e. none."""
    from scipy.spatial import cKDTree

    if len(points) <= k:
        return radius
    idx = np.linspace(0, len(points) - 1, min(sample, len(points))).astype(int)
    d, _ = cKDTree(points).query(points[idx], k=k + 1)
    dk = float(np.median(d[:, k]))
    return radius if dk <= radius else factor * dk


def _ordered_sample(cloud: Cloud, config: FeatureConfig, viewpoint, sample: int = 2000):
    """``PreparedCloud.sample``: every k-th input point with normals as the fine cloud's.
    k follows the input's spacing s (the median distance to the nearest other point, of
    ``sample`` points taken by their order): ``ceil((fine voxel / s)^2 / 3)``, about the
    input's points per fine voxel (a scan finer than the voxel keeps about as many points
    as its fine cloud; one as sparse as it keeps all). Neither k nor the chosen points
    depend on where the cloud lies, so a moved copy of a scan yields the same points."""
    from scipy.spatial import cKDTree

    P = cloud.points
    if len(P) < 10:
        return None
    probe = np.linspace(0, len(P) - 1, min(sample, len(P))).astype(int)
    d, _ = cKDTree(P).query(P[probe], k=2, workers=cores.scipy_workers())
    s = float(np.median(d[:, 1]))
    k = 1 if s <= 0 else max(1, int(np.ceil((config.fine_voxel_m / s) ** 2 / 3.0)))
    idx = np.arange(0, len(P), k)
    if len(idx) < 10:
        return None
    smp = to_o3d(Cloud(P[idx], None if cloud.colors is None else cloud.colors[idx],
                       None if cloud.normals is None else cloud.normals[idx]))
    _normals(smp, config.normal_radius_voxels * config.fine_voxel_m, config.normal_max_nn,
             viewpoint)
    return smp


def _drop_near(pcd, kept_fine, radius: float):
    """Points of ``pcd`` within ``radius`` of the kept fine points (the coarse cloud is built
    from what survives the support-plane removal)."""
    from scipy.spatial import cKDTree

    p = np.asarray(pcd.points)
    d, _ = cKDTree(np.asarray(kept_fine.points)).query(p, distance_upper_bound=radius / 4,
                                                       workers=cores.scipy_workers())
    return pcd.select_by_index(np.flatnonzero(np.isfinite(d)))


def prepare(cloud: Cloud, config: FeatureConfig | None = None,
            viewpoint: np.ndarray | None = None, what: str = "cloud") -> PreparedCloud:
    """Fine and coarse voxel clouds with normals, and FPFH on the coarse one.

    Parameters
    ----------
    cloud : Cloud
        Points in the common frame W (metres); NaN points must be dropped already
        (``runs.clouds.check_cloud``).
    viewpoint : (3,) float, optional
        Where the sensor was, in W; normals estimated here face it.

    Raises
    ------
    InputError
        Fewer than 10 points survive the fine voxel filter.
    """
    import open3d as o3d

    config = (config or FeatureConfig()).check()
    if len(cloud) == 0 or not np.all(np.isfinite(cloud.points)):
        raise InputError(f"{what}: empty or non-finite cloud")
    pcd = to_o3d(cloud)
    fine = pcd.voxel_down_sample(config.fine_voxel_m)
    if len(fine.points) < 10:
        raise InputError(f"{what}: {len(fine.points)} points after the {config.fine_voxel_m} m "
                         "voxel filter, at least 10 needed")
    _normals(fine, config.normal_radius_voxels * config.fine_voxel_m, config.normal_max_nn,
             viewpoint)
    subject = None
    plane_dropped = False
    if config.drop_support_plane and len(fine.points) >= 100:
        o3d.utility.random.seed(0)
        with open3d_one_thread():   # Open3D's plane RANSAC repeats only on one thread
            _, inl = fine.segment_plane(config.support_plane_distance_m, 3, 200)
        if len(inl) > config.support_plane_share * len(fine.points) and \
                len(fine.points) - len(inl) >= 100:
            keep = np.ones(len(fine.points), bool)
            keep[np.asarray(inl)] = False
            subject = fine.select_by_index(np.flatnonzero(keep))
            pcd = _drop_near(pcd, subject, config.coarse_voxel_m)
            if not config.support_plane_in_icp:
                fine, subject, plane_dropped = subject, None, True
            else:
                plane = fine.select_by_index(np.asarray(inl))
                if config.support_plane_icp_voxel_m > config.fine_voxel_m:
                    plane = plane.voxel_down_sample(config.support_plane_icp_voxel_m)
                    plane.normalize_normals()
                fine = subject + plane
    # The polish steps keep the support plane; with it dropped everywhere they use ``fine``.
    sample = None if plane_dropped else _ordered_sample(cloud, config, viewpoint)
    coarse = pcd.voxel_down_sample(config.coarse_voxel_m)
    if coarse.has_normals():
        coarse.normalize_normals()
    else:
        _normals(coarse, config.normal_radius_voxels * config.coarse_voxel_m,
                 config.normal_max_nn, viewpoint)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        coarse, o3d.geometry.KDTreeSearchParamHybrid(
            radius=config.fpfh_radius_voxels * config.coarse_voxel_m,
            max_nn=config.fpfh_max_nn))
    return PreparedCloud(fine=fine, coarse=coarse, fpfh=fpfh, n_input=len(cloud),
                         subject=subject, sample=sample)
