"""A known-answer suite for pairwise alignment: does "ok" mean right?

Each case takes one scan (a real capture from PCL's test data, or a simulated frame of a
phantom), makes a source and a target from it, moves the source by a rigid motion we chose,
and aligns it back (``pairwise.align_pair``, no trusted prior, as ``register --input A
--input B``). The answer's error is known exactly:

- rotation error: the angle of ``E = target_T_source @ T_applied`` (identity when right);
- displacement error: the mean distance by which ``E`` moves the target's points (the
  issue's "mean point displacement"; independent of where the frame's origin is).

A case is a **false ok** when the status is ok and the error exceeds 1 deg or 5 mm: the
outcome that must never happen. Cases vary the rotation (random axis, 0-180 deg, about the
scan's centroid), the translation (random direction, 0-0.3 m), the overlap (source and
target are two slabs of the scan along a random direction sharing 30-70 % of its points, or
an exact copy), Gaussian noise on the source (0-1 mm) and uniform outliers in its bounding
box (0-5 %). Every random draw comes from the case's seed.

The scans fall in four groups (``SCANS``), reported apart:

- ``real``: PCL's real captures (the stereo mug scene, the RGB-D milk carton scene, and two
  range scans of the Stanford bunny);
- ``phantom``: simulated d435i frames of the wound phantoms (venous, pressure, undercut) and
  of the leg;
- ``scene``: a simulated d435i frame of a cluttered table (boxes and a lying cylinder);
- ``symmetric``: shapes whose pose a rigid alignment cannot fix (a plane, a sphere cap, a
  half cylinder, the cylinder phantom on its table seen from above): every case of them must
  be refused, and one that is ok and more than 1 deg / 5 mm off the applied motion is a
  false ok like any other.

Cases come in four kinds: ``exact`` (an exact copy moved by up to 30 deg and 0.1 m, the
accuracy target), ``large`` (an exact copy turned 30-180 deg), ``partial`` (30-70 %
overlap, with noise and outliers) and ``noisy`` (the whole scan, with noise and outliers).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from surfcli.geometry.transforms import make_pose, rotation_angle
from surfcli.runs.clouds import Cloud

REAL_SCANS = ("table_scene_mug_stereo_textured.pcd", "milk_cartoon_all_small_clorox.pcd",
              "bun0.pcd", "bun4.pcd")
PHANTOM_SCANS = ("sim_wound_venous_d435i", "sim_wound_pressure_d435i",
                 "sim_wound_undercut_d435i", "sim_leg_d435i")
SCENE_SCANS = ("sim_cluttered_d435i",)
SYMMETRIC_SCANS = ("synthetic_plane", "synthetic_sphere_cap", "synthetic_half_cylinder",
                   "sim_cylinder_d435i")
SIM_SCANS = PHANTOM_SCANS + SCENE_SCANS + ("sim_cylinder_d435i",)
ALL_SCANS = REAL_SCANS + PHANTOM_SCANS + SCENE_SCANS + SYMMETRIC_SCANS
KINDS = ("exact", "large", "partial", "noisy")
FALSE_OK_DEG, FALSE_OK_M = 1.0, 0.005


def scan_group(name: str) -> str:
    """``real``, ``phantom``, ``scene`` or ``symmetric`` (module docstring)."""
    for group, names in (("real", REAL_SCANS), ("phantom", PHANTOM_SCANS),
                         ("scene", SCENE_SCANS), ("symmetric", SYMMETRIC_SCANS)):
        if name in names:
            return group
    return "other"


def scan_features(name: str):
    """The feature configuration a scan is aligned with: the bunny scans (~400 points over
    15 cm) need a 5 mm coarse voxel, as ``register --coarse-voxel 0.005`` (the default 20 mm
    leaves a dozen coarse points); every other scan the default."""
    from surfcli.registration.features import FeatureConfig

    return FeatureConfig(coarse_voxel_m=0.005) if name.startswith("bun") else None


@dataclass
class Case:
    """One known-answer case (all lengths in metres)."""

    scan: str
    seed: int
    angle_deg: float
    translation_m: float
    overlap: float
    """Share of the scan's points that source and target both hold; 1.0 is an exact copy."""
    noise_m: float = 0.0
    outliers: float = 0.0
    kind: str = ""
    """``exact``, ``large``, ``partial`` or ``noisy`` (module docstring); "" for a hand-made
    case."""

    @property
    def exact(self) -> bool:
        return self.overlap >= 1.0 and self.noise_m == 0 and self.outliers == 0

    @property
    def group(self) -> str:
        return scan_group(self.scan)

    @property
    def category(self) -> str:
        return f"{self.group}/{self.kind or 'hand-made'}"


@dataclass
class CaseResult:
    case: Case
    status: str
    reasons: list[str]
    rotation_error_deg: float
    displacement_error_m: float
    seconds: float
    evidence: dict = field(default_factory=dict)

    @property
    def wrong(self) -> bool:
        return self.rotation_error_deg > FALSE_OK_DEG or self.displacement_error_m > FALSE_OK_M

    @property
    def false_ok(self) -> bool:
        return self.status == "ok" and self.wrong

    def row(self) -> dict:
        return {**asdict(self.case), "group": self.case.group, "status": self.status, "reasons": self.reasons,
                "rotation_error_deg": self.rotation_error_deg,
                "displacement_error_m": self.displacement_error_m,
                "false_ok": self.false_ok, "seconds": self.seconds}


def sim_scan(name: str) -> Cloud:
    """A simulated d435i frame as a cloud in the camera frame: a wound phantom from 0.35 m
    along the wound's normal, the leg from 0.6 m above and 20 deg off vertical, the cylinder
    phantom from 0.3 m above with the image's long side across its axis (its ends, 0.4 m
    apart, stay out of the 58 deg vertical field of view: nothing fixes a slide along the
    axis), or the cluttered table from 0.4 m, 25 deg off vertical."""
    from surfcli.geometry.transforms import look_at
    from surfcli.registration.composite import frame_points
    from surfcli.registration.synthetic import cluttered_scene, wound_view
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import SimCamera, get_sensor

    wounds = {"sim_wound_venous_d435i": "wound-venous",
              "sim_wound_pressure_d435i": "wound-pressure",
              "sim_wound_undercut_d435i": "wound-undercut"}
    if name in wounds:
        scene = make_phantom(wounds[name], seed=0)
        c, n = wound_view(scene)
        pose = look_at(c + 0.35 * n, c)
    elif name == "sim_leg_d435i":
        scene = make_phantom("leg", seed=0)
        c = np.array([0.0, 0.0, 0.09])
        pose = look_at(c + 0.6 * np.array([np.sin(np.radians(20)), 0.0,
                                           np.cos(np.radians(20))]), c)
    elif name == "sim_cylinder_d435i":
        scene = make_phantom("cylinder", seed=0)
        c = np.array([0.0, 0.0, 0.055])
        pose = look_at(c + np.array([0.0, 0.0, 0.3]), c, up=(1.0, 0.0, 0.0))
    elif name == "sim_cluttered_d435i":
        scene = cluttered_scene()
        c = np.array([0.0, 0.0, 0.04])
        pose = look_at(c + np.array([0.17, 0.0, 0.36]), c)
    else:
        raise ValueError(f"unknown simulated scan {name!r}; valid: {', '.join(SIM_SCANS)}")
    frame = SimCamera(get_sensor("d435i"), SceneRaycaster(scene), seed=0).capture(pose)
    pts, col = frame_points(frame.depth_m, frame.color, frame.K, np.eye(4), 1, 0.0, 2.0)
    return Cloud(pts, col)


def synthetic_scan(name: str, n: int = 40_000, seed: int = 0) -> Cloud:
    """A symmetric shape sampled uniformly with 0.3 mm Gaussian noise (no colour): a
    0.3 x 0.3 m plane, a sphere cap (radius 80 mm, 120 deg across), or a half cylinder
    (radius 50 mm, 0.3 m long), the side a camera sees."""
    rng = np.random.default_rng(seed)
    if name == "synthetic_plane":
        p = np.column_stack([rng.uniform(-0.15, 0.15, (n, 2)), np.zeros(n)])
    elif name == "synthetic_sphere_cap":
        z = rng.uniform(np.cos(np.radians(60)), 1.0, n)
        a = rng.uniform(0, 2 * np.pi, n)
        r = np.sqrt(1 - z * z)
        p = 0.08 * np.column_stack([r * np.cos(a), r * np.sin(a), z])
    elif name == "synthetic_half_cylinder":
        a = rng.uniform(0, np.pi, n)
        p = np.column_stack([0.05 * np.cos(a), rng.uniform(-0.15, 0.15, n), 0.05 * np.sin(a)])
    else:
        raise ValueError(f"unknown synthetic scan {name!r}")
    return Cloud(p + rng.normal(0.0, 0.0003, p.shape))


def load_scans(pcl_dir: str | Path | None, names=ALL_SCANS,
               max_points: int | None = 20_000, seed: int = 0) -> dict[str, Cloud]:
    """The scans of the suite, each randomly thinned to ``max_points`` (seeded) so that 200
    cases fit in a benchmark run; real scans missing from ``pcl_dir`` are left out."""
    from surfcli.runs.clouds import read_cloud

    out = {}
    for k, name in enumerate(names):
        if name.startswith("sim_"):
            c = sim_scan(name)
        elif name.startswith("synthetic_"):
            c = synthetic_scan(name, seed=seed + k)
        else:
            p = Path(pcl_dir or "") / name
            if pcl_dir is None or not p.is_file():
                continue
            c = read_cloud(p)
        if max_points and len(c) > max_points:
            c = c.select(np.sort(np.random.default_rng(seed + k).choice(len(c), max_points,
                                                                        replace=False)))
        out[name] = c
    return out


def make_cases(scans: list[str], n: int, seed: int = 0, max_angle_deg: float = 180.0,
               max_translation_m: float = 0.3) -> list[Case]:
    """``n`` cases over ``scans``: each round takes every scan twice and each symmetric one
    once (they only have to be refused), and each scan's cases cycle through the kinds
    exact, partial, large, exact, noisy, partial, exact, partial, large, noisy (30 % exact
    copies within 30 deg, 30 % partial overlaps, 20 % large rotations, 20 % noisy copies)."""
    cycle = ("exact", "partial", "large", "exact", "noisy", "partial", "exact", "partial",
             "large", "noisy")
    rnd = [s for s in scans if scan_group(s) != "symmetric"] * 2 + \
        [s for s in scans if scan_group(s) == "symmetric"]
    rnd = sorted(rnd, key=list(scans).index)
    rng = np.random.default_rng(seed)
    count = dict.fromkeys(scans, 0)
    cases = []
    for i in range(n):
        scan = rnd[i % len(rnd)]
        kind = cycle[count[scan] % len(cycle)]
        count[scan] += 1
        cseed = seed * 100_003 + i
        if kind == "exact":
            c = Case(scan, cseed, float(rng.uniform(0, 30)), float(rng.uniform(0, 0.1)), 1.0)
        elif kind == "large":
            c = Case(scan, cseed, float(rng.uniform(30, max_angle_deg)),
                     float(rng.uniform(0, max_translation_m)), 1.0)
        else:
            c = Case(scan, cseed, float(rng.uniform(0, max_angle_deg)),
                     float(rng.uniform(0, max_translation_m)),
                     float(rng.choice([0.3, 0.4, 0.5, 0.6, 0.7])) if kind == "partial" else 1.0,
                     float(rng.choice([0.0, 0.0005, 0.001])),
                     float(rng.choice([0.0, 0.02, 0.05])))
            if kind == "noisy" and c.noise_m == 0 and c.outliers == 0:
                c.noise_m = 0.0005
        c.kind = kind
        cases.append(c)
    return cases


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def build_case(cloud: Cloud, case: Case) -> tuple[Cloud, Cloud, np.ndarray]:
    """(source moved by T, target, T): ``T`` maps the source's original coordinates to its
    moved ones, so the right answer is ``target_T_source = inv(T)``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(case.seed)
    P = cloud.points
    src_idx = tgt_idx = np.arange(len(P))
    if case.overlap < 1.0:
        # Two slabs along a random direction: source the first (1 + o) / 2 of the points,
        # target the last (1 + o) / 2, so they share the middle o.
        s = P @ _unit(rng)
        lo, hi = np.quantile(s, [(1 - case.overlap) / 2, (1 + case.overlap) / 2])
        src_idx, tgt_idx = np.flatnonzero(s <= hi), np.flatnonzero(s >= lo)
    src = P[src_idx].copy()
    if case.noise_m > 0:
        src += rng.normal(0.0, case.noise_m, src.shape)
    if case.outliers > 0:
        k = int(case.outliers * len(src))
        src = np.vstack([src, rng.uniform(src.min(0), src.max(0), (k, 3))])
    c = P.mean(axis=0)
    R = Rotation.from_rotvec(np.radians(case.angle_deg) * _unit(rng)).as_matrix()
    T = make_pose(R, c - R @ c + case.translation_m * _unit(rng))
    col = None
    if cloud.colors is not None:
        col = cloud.colors[src_idx]
        if len(src) > len(col):
            col = np.vstack([col, np.full((len(src) - len(col), 3), 128, np.uint8)])
    return Cloud(src @ R.T + T[:3, 3], col), Cloud(P[tgt_idx], None if cloud.colors is None
                                                   else cloud.colors[tgt_idx]), T


def errors(target_T_source: np.ndarray, T_applied: np.ndarray,
           target_points: np.ndarray) -> tuple[float, float]:
    """Rotation error (deg) and mean displacement of ``target_points`` (m) of an answer."""
    E = target_T_source @ T_applied
    d = target_points @ E[:3, :3].T + E[:3, 3] - target_points
    return (float(np.degrees(rotation_angle(np.eye(3), E[:3, :3]))),
            float(np.mean(np.linalg.norm(d, axis=1))))


def run_case(cloud: Cloud, case: Case, align_config=None, feature_config=None) -> CaseResult:
    """Align one case as ``register --input`` does (two files, identity prior)."""
    from surfcli.errors import InputError
    from surfcli.registration.align import AlignConfig, Recording, align_recordings

    src, tgt, T = build_case(cloud, case)
    cfg = align_config or AlignConfig()
    if feature_config is not None:
        cfg = replace(cfg, features=feature_config)
    t0 = time.perf_counter()
    try:
        res = align_recordings([Recording("target", tgt, np.eye(4)),
                                Recording("source", src, np.eye(4))], cfg)
    except InputError as exc:
        return CaseResult(case, "refused", [str(exc)], float("nan"), float("nan"),
                          time.perf_counter() - t0)
    e = res.edges[0]
    # ref_T_input[1] maps the source file into the target's frame: the answer.
    rot, disp = errors(res.ref_T_input[1], T, tgt.points)
    # An edge that passed its checks can still fail the stage's final re-evaluation
    # (``align_recordings``): its message is the reason then.
    reasons = list(e.reasons) or ([res.failed] if res.failed else [])
    return CaseResult(case, "failed" if res.failed else "ok", reasons, rot, disp,
                      time.perf_counter() - t0,
                      {k: e.evidence.get(k) for k in ("score", "rival_score",
                                                      "independent_agreeing", "conditioning",
                                                      "cross_residual_m", "own_residual_m",
                                                      "forward_backward_m")})


_POOL_STATE: dict = {}


def _pool_case(i: int) -> CaseResult:
    scans, cases, cfg = _POOL_STATE["args"]
    return run_case(scans[cases[i].scan], cases[i], cfg, scan_features(cases[i].scan))


def run_suite(scans: dict[str, Cloud], cases: list[Case], align_config=None,
              on_case=None, workers: int = 1) -> list[CaseResult]:
    """Run ``cases`` (results in the cases' order); ``workers`` > 1 runs them in that many
    forked processes (each case is independent and seeded, so the results do not depend on
    it), ``on_case`` sees each result as it finishes."""
    if workers <= 1:
        out = []
        for case in cases:
            r = run_case(scans[case.scan], case, align_config, scan_features(case.scan))
            out.append(r)
            if on_case:
                on_case(r)
        return out
    import multiprocessing as mp

    # Import what the cases use before forking, so every worker runs the same code.
    import surfcli.registration.align  # noqa: F401

    _POOL_STATE["args"] = (scans, cases, align_config)
    res: list[CaseResult | None] = [None] * len(cases)
    try:
        with mp.get_context("fork").Pool(workers) as pool:
            for i, r in zip(range(len(cases)), pool.imap(_pool_case, range(len(cases)))):
                res[i] = r
                if on_case:
                    on_case(r)
    finally:
        _POOL_STATE.clear()
    return res  # type: ignore[return-value]


ANGLE_BINS = (0, 30, 60, 90, 120, 150, 180.0001)
OVERLAP_BINS = ((0.3, 0.45), (0.45, 0.65), (0.65, 0.99), (0.99, 1.01))


def ok_table(results: list[CaseResult]) -> list[list[str]]:
    """Share of cases marked ok (ok / cases) per rotation-angle bin (rows) and overlap bin
    (columns); every case is solvable (≥ 30 % overlap of a scan whose geometry fixes the
    pose)."""
    head = ["rotation \\ overlap"] + [("exact copy" if lo > 0.98 else f"{lo:.2f}-{hi:.2f}")
                                      for lo, hi in OVERLAP_BINS] + ["all"]
    rows = [head]
    for a0, a1 in zip(ANGLE_BINS[:-1], ANGLE_BINS[1:]):
        row = [f"{a0:.0f}-{min(a1, 180):.0f} deg"]
        sel_a = [r for r in results if a0 <= r.case.angle_deg < a1]
        for lo, hi in OVERLAP_BINS + ((0, 2),):
            sel = [r for r in sel_a if lo <= r.case.overlap < hi]
            ok = sum(r.status == "ok" for r in sel)
            row.append(f"{ok}/{len(sel)}" if sel else "-")
        rows.append(row)
    return rows


def category_table(results: list[CaseResult]) -> list[dict]:
    """Per scan group and case kind (``Case.category``): cases, ok, false ok, wrong answers
    among the failed, and the worst error of an ok case."""
    rows = []
    for cat in sorted({r.case.category for r in results}):
        sel = [r for r in results if r.case.category == cat]
        ok = [r for r in sel if r.status == "ok"]
        rows.append({"category": cat, "cases": len(sel), "ok": len(ok),
                     "false_ok": sum(r.false_ok for r in sel),
                     "wrong_failed": sum(r.wrong for r in sel if r.status != "ok"),
                     "worst_ok_deg": max((r.rotation_error_deg for r in ok), default=None),
                     "worst_ok_mm": max((1000 * r.displacement_error_m for r in ok),
                                        default=None),
                     "scans": sorted({r.case.scan for r in sel})})
    return rows
