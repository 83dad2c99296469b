"""The alignment stage (Filko §5.3): recordings → pairwise edges → pose graph → transforms.

"If there is only one recording, no alignment is needed. If there are two recordings, then a
pairwise alignment is applied and if there are three or more recordings then a pose graph
optimization is also performed."

Frames: every recording arrives in a common frame W with its prior already applied
(``W_T_input``: the reported ``base_T_cam`` of a frame, so W is the base frame; identity or
``--init`` for files). Alignment finds a correction ``C_i`` per recording with ``C_ref = I``,
and the answer is ``ref_T_input = C_i @ W_T_input``. For a capture that is the refined
``base_T_cam`` of each frame, with the reference frame's reported pose taken as exact.

Pairs: with a trusted prior (captures, ``--init``) only pairs whose coarse clouds overlap in W
are aligned (share of coarse source points within two coarse voxels of the target
>= ``min_overlap``); without one every pair is tried, and pairs that fail are reported and
left out of the graph. The stage fails when a recording cannot be connected to the reference
by successful alignments, or when an edge kept by the optimisation ends out of bounds.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from surfcli import cores
from surfcli.errors import InputError, NoAnswerError
from surfcli.registration.features import FeatureConfig, PreparedCloud, prepare
from surfcli.registration.pairwise import (PairwiseConfig, PairwiseResult, align_pair,
                                          overlap_scores)
from surfcli.registration.pose_graph import PoseGraphConfig, optimize
from surfcli.runs.clouds import Cloud

PAIR_MODES = ("auto", "all", "overlap")


@dataclass
class AlignConfig:
    """Configuration of ``register --method align`` (written to ``config/register.json``)."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    """Fine and coarse voxel clouds, normals and FPFH (Filko §5.2)."""
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    """RANSAC and the two ICP steps (Filko §5.3)."""
    pose_graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    """Global optimisation with three or more recordings (Filko §5.3)."""
    pairs: str = "auto"
    """Which pairs to align: ``all``, ``overlap`` (by the prior), or ``auto`` (overlap with a
    trusted prior, else all)."""
    min_overlap: float = 0.1
    """``overlap``: share of coarse source points near the target needed to try a pair."""
    output_voxel_m: float | None = None
    """Voxel of the fused aligned cloud; default the fine voxel (2 mm)."""

    def check(self) -> "AlignConfig":
        self.features.check()
        if self.pairs not in PAIR_MODES:
            raise InputError(f"unknown pair selection {self.pairs!r}",
                             hint="valid: " + ", ".join(PAIR_MODES))
        return self


@dataclass
class Recording:
    """One recording in the common frame W.

    Attributes
    ----------
    name : str
        Frame file or input path.
    cloud : Cloud
        Points in W (the prior applied).
    W_T_input : (4, 4) float64
        The prior: maps the recording's own coordinates (camera frame, file frame) into W.
    viewpoint : (3,) float64 or None
        Sensor position in W (normals face it).
    true_T_input : (4, 4) float64 or None
        Ground truth (simulation: ``base_T_cam_true``).
    """

    name: str
    cloud: Cloud
    W_T_input: np.ndarray
    viewpoint: np.ndarray | None = None
    true_T_input: np.ndarray | None = None


@dataclass
class AlignmentResult:
    """Corrections, answers and every edge of an alignment.

    Attributes
    ----------
    names : list of str
    ref_T_input : (n, 4, 4) float64
        Each recording's own coordinates into the reference frame.
    W_T_corrected : (n, 4, 4) float64
        Corrections ``C_i`` applied in W.
    edges : list of PairwiseResult
        Every pair tried, successful or not.
    final : dict of (source, target) to (fitness, inlier_rmse)
        Each used edge re-evaluated at the optimised poses.
    pruned : list of (source, target)
        Edges the pose graph dropped.
    cloud : Cloud or None
        The aligned recordings fused at ``output_voxel_m`` (with ``count``); None on failure.
    failed : str or None
    """

    names: list[str]
    ref_T_input: np.ndarray
    W_T_corrected: np.ndarray
    edges: list[PairwiseResult]
    final: dict[tuple[int, int], tuple[float, float]]
    pruned: list[tuple[int, int]]
    cloud: Cloud | None
    failed: str | None
    pose_graph: bool
    seconds: float
    seconds_pose_graph: float = 0.0
    config: dict[str, Any] = field(default_factory=dict)

    def raise_if_failed(self) -> None:
        if self.failed:
            raise NoAnswerError(f"alignment failed: {self.failed}")

    def edge_table(self) -> list[dict[str, Any]]:
        rows = []
        for e in self.edges:
            d = e.summary()
            key = (e.source, e.target)
            d["used"] = e.ok and key not in self.pruned
            if key in self.pruned:
                d["status"] = "pruned"
            if key in self.final:
                d["final_fitness"], d["final_inlier_rmse_m"] = self.final[key]
            rows.append(d)
        return rows

    def summary(self) -> dict[str, Any]:
        ok = sum(e.ok for e in self.edges)
        return {"method": "align", "status": "failed" if self.failed else "ok",
                "reason": self.failed, "recordings": len(self.names),
                "pairs_tried": len(self.edges), "pairs_ok": ok, "pruned": len(self.pruned),
                "pose_graph": self.pose_graph,
                "points": None if self.cloud is None else len(self.cloud),
                "seconds": round(self.seconds, 3),
                "seconds_pose_graph": round(self.seconds_pose_graph, 3)}


def _overlap(a: PreparedCloud, b: PreparedCloud, radius: float) -> float:
    from scipy.spatial import cKDTree

    pa, pb = np.asarray(a.coarse.points), np.asarray(b.coarse.points)
    d, _ = cKDTree(pb).query(pa, distance_upper_bound=radius, workers=cores.scipy_workers())
    return float(np.mean(np.isfinite(d)))


def choose_pairs(prepared: list[PreparedCloud], config: AlignConfig,
                 trusted_prior: bool) -> list[tuple[int, int]]:
    """(source, target) pairs to align, target < source."""
    n = len(prepared)
    pairs = [(j, i) for j in range(n) for i in range(j)]
    mode = config.pairs if config.pairs != "auto" else ("overlap" if trusted_prior else "all")
    if mode == "all" or n <= 2:
        return pairs
    r = 2.0 * config.features.coarse_voxel_m
    return [(j, i) for j, i in pairs
            if max(_overlap(prepared[j], prepared[i], r),
                   _overlap(prepared[i], prepared[j], r)) >= config.min_overlap]


class AlignCache:
    """Prepared clouds and pair alignments kept between calls of ``align_recordings`` on a
    growing set of recordings: the NBV loop (§5.3) re-aligns every view after each new
    one, and a pair of unchanged recordings aligns to the same answer each time. A
    recording is known by a digest of its name, cloud (points, colours, normals) and
    viewpoint; a pair by both digests, its indices and the call's prior and graph flags.
    A call with another configuration empties the cache. It holds the prepared clouds
    (with their trees), so it lives as long as the loop that owns it."""

    def __init__(self):
        self._config: str | None = None
        self._prepared: dict[bytes, PreparedCloud] = {}
        self._pairs: dict[tuple, PairwiseResult] = {}
        self.hits = 0

    @staticmethod
    def digest(r: Recording) -> bytes:
        import hashlib

        h = hashlib.blake2b(r.name.encode(), digest_size=16)
        for a in (r.cloud.points, r.cloud.colors, r.cloud.normals, r.viewpoint):
            h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
        return h.digest()

    def use(self, config: AlignConfig) -> None:
        key = repr(config_dict(config))
        if key != self._config:
            self._config, self._prepared, self._pairs = key, {}, {}

    def _memo(self, table: dict, key, make: Callable[[], Any]):
        if key in table:
            self.hits += 1
        else:
            table[key] = make()
        return table[key]

    def prepared(self, key: bytes, make: Callable[[], PreparedCloud]) -> PreparedCloud:
        return self._memo(self._prepared, key, make)

    def pair(self, key: tuple, make: Callable[[], PairwiseResult]) -> PairwiseResult:
        return self._memo(self._pairs, key, make)


def align_recordings(recordings: list[Recording], config: AlignConfig | None = None,
                     trusted_prior: bool = False, reference: int = 0,
                     on_step: Callable[[str], None] | None = None,
                     cache: AlignCache | None = None) -> AlignmentResult:
    """Align recordings (Filko §5.3); see the module docstring.

    Returns the result also when the alignment failed (``failed`` says why, ``cloud`` is
    None), so the caller can write the report; ``raise_if_failed`` turns it into exit code 1.
    ``cache`` keeps prepared clouds and pair alignments for the next call (``AlignCache``).

    Raises
    ------
    InputError
        Fewer than two recordings, or a recording too small to align.
    """
    from surfcli.registration.composite import VoxelFusion

    config = (config or AlignConfig()).check()
    t0 = time.perf_counter()
    n = len(recordings)
    if n < 2:
        raise InputError(f"alignment needs at least two recordings, got {n}")
    cache = cache or AlignCache()
    cache.use(config)
    keys = [cache.digest(r) for r in recordings]
    prepared = [cache.prepared(k, lambda r=r: prepare(r.cloud, config.features, r.viewpoint,
                                                       r.name))
                for k, r in zip(keys, recordings)]
    if on_step:
        on_step("prepared")
    pairs = choose_pairs(prepared, config, trusted_prior)
    use_graph = n >= 3
    edges = []
    for s, t in pairs:
        edges.append(cache.pair(
            (keys[s], keys[t], s, t, trusted_prior, use_graph),
            lambda s=s, t=t: align_pair(prepared[s], prepared[t], config.pairwise,
                                        config.features.coarse_voxel_m, trusted_prior, s, t,
                                        with_information=use_graph)))
        if on_step:
            on_step(f"pair {s}-{t}")
    failed = None
    C = np.tile(np.eye(4), (n, 1, 1))
    pruned: list[tuple[int, int]] = []
    t_graph = 0.0
    if not use_graph:
        e = edges[0]
        if e.ok:
            C[1] = e.target_T_source  # C_0 = I: C_1 = e (see pose_graph's edge convention)
        else:
            failed = f"recordings 1 -> 0: {e.failed}"
    else:
        try:
            g = optimize(n, edges, config.pose_graph, reference)
            C, pruned, t_graph = g.W_T_node, g.pruned, g.seconds
        except NoAnswerError as exc:
            bad = [f"{e.source} -> {e.target}: {e.failed}" for e in edges if not e.ok][:3]
            failed = str(exc) + (f" ({'; '.join(bad)})" if bad else "")
    if n == 2 and failed is None and reference != 0:
        C = np.linalg.inv(C[reference]) @ C
    final: dict[tuple[int, int], tuple[float, float]] = {}
    if failed is None:
        pc = config.pairwise
        for e in edges:
            if not e.ok or (e.source, e.target) in pruned:
                continue
            T = np.linalg.inv(C[e.target]) @ C[e.source]
            # The pair's own overlap rule: the larger of the two directions' matched shares
            # (a small cloud inside a large one matches fully one way only).
            f, fr, rmse, _ = overlap_scores(prepared[e.source], prepared[e.target], T,
                                            pc.fine_icp_distance_m)
            final[(e.source, e.target)] = (max(f, fr), rmse)
            if rmse > pc.max_rmse_m or max(f, fr) < pc.min_fitness:
                failed = (f"edge {e.source} -> {e.target} ends at fitness {max(f, fr):.3f}, "
                          f"RMSE {1000 * rmse:.2f} mm "
                          + ("after the pose graph" if use_graph else "on re-evaluation"))
    cloud = None
    if failed is None:
        fusion = VoxelFusion(config.output_voxel_m or config.features.fine_voxel_m)
        has_color = all(r.cloud.colors is not None for r in recordings)
        for r, Ci in zip(recordings, C):
            fusion.add(r.cloud.points @ Ci[:3, :3].T + Ci[:3, 3],
                       r.cloud.colors if has_color else None)
        cloud = fusion.result()
    ref_T_input = np.stack([Ci @ r.W_T_input for Ci, r in zip(C, recordings)])
    return AlignmentResult(names=[r.name for r in recordings], ref_T_input=ref_T_input,
                           W_T_corrected=C, edges=edges, final=final, pruned=pruned,
                           cloud=cloud, failed=failed, pose_graph=use_graph,
                           seconds=time.perf_counter() - t0, seconds_pose_graph=t_graph,
                           config=config_dict(config))


def config_dict(config: AlignConfig) -> dict[str, Any]:
    return asdict(config)


# -- recordings ---------------------------------------------------------------------------

def capture_recordings(capture_dir, frame_step: int = 1, pixel_stride: int = 1,
                       max_depth_m: float = 2.0, frames: list[int] | None = None
                       ) -> list[Recording]:
    """The frames of a capture as recordings in the base frame (reported poses)."""
    from surfcli.registration.composite import capture_frame_files, frame_points, iter_frames

    files, _ = capture_frame_files(capture_dir)
    idx = frames if frames is not None else list(range(0, len(files), frame_step))
    bad = [i for i in idx if not 0 <= i < len(files)]
    if bad:
        raise InputError(f"frame(s) {bad} not in the capture ({len(files)} frames)")
    recs = []
    for i, frame in zip(idx, iter_frames([files[i] for i in idx])):
        pts, col = frame_points(frame.depth_m, frame.color, frame.K, frame.base_T_cam,
                                pixel_stride, 0.0, max_depth_m)
        if len(pts) == 0:
            raise InputError(f"{files[i]}: frame has no valid depth")
        recs.append(Recording(files[i].name, Cloud(pts, col), frame.base_T_cam.copy(),
                              frame.base_T_cam[:3, 3].copy(), frame.base_T_cam_true))
    return recs


def file_recordings(paths, init: np.ndarray | None = None, units: str = "m") -> list[Recording]:
    """Clouds from files (PLY, PCD, NPZ) in ``units`` (m or mm); ``init`` (n, 4, 4) optional
    priors ``ref_T_input``."""
    from surfcli.runs.clouds import read_cloud

    recs = []
    for k, p in enumerate(paths):
        c = read_cloud(p, min_points=10, units=units)
        T = np.eye(4) if init is None else np.asarray(init[k], dtype=np.float64)
        if init is not None:
            c = Cloud(c.points @ T[:3, :3].T + T[:3, 3], c.colors,
                      None if c.normals is None else c.normals @ T[:3, :3].T, c.attributes)
        recs.append(Recording(str(p), c, T))
    return recs
