"""Pose-graph optimisation over all overlapping pairs (Filko §5.3, Open3D; Choi et al. 2015).

Nodes are recordings with their correction ``W'_T_i`` (maps recording i, in W with its prior,
into the aligned frame W'); an edge (i → j) is a successful pairwise alignment
``j_T_i = inv(W'_T_j) @ W'_T_i`` with its information matrix. Open3D's Levenberg-Marquardt
minimises the Mahalanobis residuals of all edges; edges between neighbouring recordings
(|i - j| = 1) are "odometry" and always kept, the others are loop closures that the line
process may prune when they disagree with the rest. The reference recording stays fixed.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from surfcli.cores import open3d_one_thread
from surfcli.errors import NoAnswerError
from surfcli.registration.pairwise import PairwiseResult


@dataclass
class PoseGraphConfig:
    """Open3D's global optimisation of the pose graph."""

    max_correspondence_distance_m: float = 0.005
    """Distance used for the line-process weights: the fine ICP distance (Filko §5.3)."""
    edge_prune_threshold: float = 0.25
    """Loop-closure edges whose line-process weight falls below this are pruned (Open3D)."""
    preference_loop_closure: float = 1.0
    """Weight of loop closures against odometry edges (Open3D's default for RGB-D, 0.1, is for
    drifting odometry; here every edge is a full alignment)."""


@dataclass
class PoseGraphResult:
    """Attributes: ``W_T_node`` (n, 4, 4) corrections with the reference at identity;
    ``pruned`` (source, target) of edges the optimisation dropped."""

    W_T_node: np.ndarray
    pruned: list[tuple[int, int]] = field(default_factory=list)
    seconds: float = 0.0


def spanning_tree_poses(n: int, edges: list[PairwiseResult], reference: int = 0) -> np.ndarray:
    """Initial node corrections by walking the successful edges from ``reference``, best
    fitness first (a maximum spanning tree, Prim's order).

    Raises
    ------
    NoAnswerError
        A recording has no chain of successful alignments to the reference.
    """
    adj: dict[int, list[tuple[float, int, np.ndarray]]] = {i: [] for i in range(n)}
    for e in edges:
        if e.ok:
            # e.target_T_source = inv(W_T_t) W_T_s  =>  W_T_s = W_T_t e,  W_T_t = W_T_s inv(e)
            adj[e.target].append((e.fitness, e.source, e.target_T_source))
            adj[e.source].append((e.fitness, e.target, np.linalg.inv(e.target_T_source)))
    poses = np.full((n, 4, 4), np.nan)
    poses[reference] = np.eye(4)
    done = {reference}
    frontier = [(f, j, reference, T) for f, j, T in adj[reference]]
    while frontier:
        frontier.sort(key=lambda x: -x[0])
        f, j, i, T = frontier.pop(0)
        if j in done:
            continue
        poses[j] = poses[i] @ T
        done.add(j)
        frontier += [(f2, k, j, T2) for f2, k, T2 in adj[j] if k not in done]
    missing = sorted(set(range(n)) - done)
    if missing:
        raise NoAnswerError(f"recording(s) {', '.join(map(str, missing))} could not be aligned "
                            "to the reference: every alignment involving them failed")
    return poses


def optimize(n: int, edges: list[PairwiseResult], config: PoseGraphConfig | None = None,
             reference: int = 0, initial: np.ndarray | None = None) -> PoseGraphResult:
    """Optimise the corrections of ``n`` recordings from the successful ``edges``."""
    import open3d as o3d

    config = config or PoseGraphConfig()
    t0 = time.perf_counter()
    reg = o3d.pipelines.registration
    init = spanning_tree_poses(n, edges, reference) if initial is None else initial
    graph = reg.PoseGraph()
    for i in range(n):
        graph.nodes.append(reg.PoseGraphNode(init[i]))
    used = []
    for e in edges:
        if not e.ok:
            continue
        uncertain = abs(e.source - e.target) != 1
        graph.edges.append(reg.PoseGraphEdge(e.source, e.target, e.target_T_source,
                                             e.information, uncertain=uncertain))
        used.append((e.source, e.target))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=config.max_correspondence_distance_m,
        edge_prune_threshold=config.edge_prune_threshold,
        preference_loop_closure=config.preference_loop_closure, reference_node=reference)
    # one thread: the same graph gives the same poses to the last bit (cores.open3d_one_thread)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), \
            open3d_one_thread():
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    kept = {(int(e.source_node_id), int(e.target_node_id)) for e in graph.edges}
    poses = np.stack([np.asarray(nd.pose) for nd in graph.nodes])
    poses = np.linalg.inv(poses[reference]) @ poses  # the reference stays the identity
    return PoseGraphResult(W_T_node=poses, pruned=[p for p in used if p not in kept],
                           seconds=time.perf_counter() - t0)


def unreachable(n: int, edges: list[tuple[int, int]], reference: int = 0) -> list[int]:
    """Nodes with no path of ``edges`` to ``reference``."""
    adj: dict[int, set[int]] = {i: set() for i in range(n)}
    for s, t in edges:
        adj[s].add(t)
        adj[t].add(s)
    seen, q = {reference}, deque([reference])
    while q:
        i = q.popleft()
        for j in adj[i] - seen:
            seen.add(j)
            q.append(j)
    return sorted(set(range(n)) - seen)
