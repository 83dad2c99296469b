"""Every example in every command's ``--help`` is run, as a user would type it.

Each example runs in-process through the real entry point (the error mapping included), with
the working directory a fresh copy of one prepared world: the scenes the examples name, a leg
run ``runs/a`` with its top frame localized and its sweep registered, recordings to import
(a TUM folder, bags written by rosbags, a millimetre cloud folder, as in test_import), the real captures of ``../shared/data/pcl``,
and, for ``--rig hardware``, a rig file whose robot is the loopback RTDE controller
(``rtde_peer``) and whose camera is the simulator's. ``"$(surfcli ...)"`` is substituted and
``| jq FILTER`` is applied to stdout by jq (``jq -e``: a null or false result fails).

An example passes when it exits 0, except the ones listed in ``FAILS`` (an address that
cannot exist on a test machine), which must fail with their one-line error and exit code.

The examples that take minutes on two cores (the paper's 70-sweep CEM, the full and the quick
scan, NBV, the sweeps study of 30 rows, the hardware moves of a whole optimisation) are marked
``EXPENSIVE``, and a few that repeat a path another example of the same command runs are
marked ``REPEATS``, and those that cost seconds and whose path another test file covers are
marked ``SECONDS``; all three run only with ``SURFCLI_EXAMPLES=all`` (``make examples``). CI
runs the rest; a new example is in the CI tier unless it is listed.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_cli_conventions import EXAMPLES  # noqa: E402

ALL = os.environ.get("SURFCLI_EXAMPLES") == "all"

EXPENSIVE = {
    "surfcli optimize runs/a --scene scenes/leg": "CEM 7 x 10 sweeps",
    "surfcli optimize runs/a --scene scenes/leg --optimizer bo --json | jq .best.score":
        "BO 20 sweeps",
    "surfcli optimize runs/a --scene scenes/leg --optimizer twin --json | jq .twin.search":
        "twin: 10 sweeps and 96 sweeps of the model",
    "surfcli optimize runs/b --rig hardware --rig-file rig.json --execute":
        "70 sweeps moved on the loopback arm",
    "surfcli nbv runs/pu --scene scenes/pu --max-views 5 --json | jq .views": "NBV, 5 views",
    "surfcli nbv runs/b --rig hardware --rig-file rig.json --execute": "NBV on the loopback arm",
    "surfcli scan runs/leg --job rus --phantom leg --seed 0": "the whole RUS job",
    "surfcli scan runs/leg --job rus --quick": "the quick RUS job",
    "surfcli scan runs/leg --resume": "resumes a RUS job",
    "surfcli scan runs/wound --job wound --phantom wound-pressure --json | jq .summary":
        "the whole wound job",
    "surfcli batch recipes/sweeps_to_target.csv --out runs/sweeps --workers 2":
        "30 optimisations",
    "surfcli optimize runs/a --scene scenes/cyl --optimizer constant --robot free":
        "19 constant sweeps",
    "surfcli optimize runs/a --scene scenes/leg --resweeps 8 --json | jq .gain_over_constant":
        "CEM 7 x 10 sweeps and 17 more",
    "surfcli optimize runs/a --scene scenes/adult --extent region --side left":
        "CEM 7 x 10 sweeps over the adult leg",
    "surfcli scan runs/adult --job rus --phantom adult-leg --quick": "the quick RUS job",
}

# Examples whose command CI already runs through another of its examples, that cost seconds
# each (a composite built, a probe plan made): run by `make examples`, to keep CI's suite
# under its ten minutes.
REPEATS = {
    "surfcli score runs/a --capture sweep": "score's composite path: the $(register) example",
    "surfcli score runs/a --capture sweep --drop-metric 3 --name sweep-no-m3":
        "score's composite path: the $(register) example",
    "surfcli usplan runs/a --side right --robot ur5e --scene scenes/leg --json":
        "usplan's sim path: --side left",
    "surfcli usplan runs/b --rig hardware --rig-file rig.json --execute":
        "usplan's hardware path: the dry run",
    "surfcli localize runs/a --capture top --json | jq .start": "localize runs/a",
    "surfcli measure runs/wound --json | jq .measures.volume": "measure runs/wound",
    "surfcli measure runs/wound --input scan.ply --units mm --rim-file rim.txt":
        "measure runs/wound (and this one measures it first)",
    "surfcli measure --compare runs/visit1 runs/visit2":
        "measure runs/wound (and this one measures two visits first)",
    "surfcli register runs/a --capture views --method align":
        "register's capture path: register runs/a --capture sweep (align: test_registration)",
    "surfcli batch rows.csv --out runs/b --scheduler tcp://head:8786 --json":
        "batch rows.csv --resume (this one waits 15 s for a scheduler that is not there)",
    "surfcli plan-placement runs/a --scene scenes/adult":
        "plan-placement runs/a (and this one builds and localizes the adult leg first)",
}

# Examples that cost seconds each and whose command and path another test file covers in CI:
# run by `make examples`, so that CI's suite stays under its ten minutes.
SECONDS = {
    "surfcli usplan runs/b --rig hardware --rig-file rig.json": "tests/test_hardware_robot.py",
    "surfcli capture runs/b --rig hardware --rig-file rig.json --sweep -0.2,0 0.2,0 --height "
    "0.35 --execute": "tests/test_safety.py, test_hardware_robot.py",
    "surfcli eval runs/pu --scene scenes/pu --icp": "tests/test_eval.py",
    "surfcli sim phantom wound-pressure --out scenes/pu": "tests/test_phantoms.py",
    "surfcli score runs/a --input \"$(surfcli register runs/a --capture sweep)\"":
        "tests/test_score.py, test_stages.py",
    "surfcli usplan runs/a --side left": "tests/test_usplan.py",
    "surfcli optimize runs/b --rig hardware --rig-file rig.json": "tests/test_hardware_jobs.py",
    "surfcli eval runs/a --scene scenes/wound --input cloud.ply --icp --json | jq .fscore":
        "tests/test_eval.py",
    "surfcli plan-placement runs/a --robot ur5e --json | jq .instruction":
        "tests/test_placement.py",
}

# (exit code, words the one-line error must contain)
FAILS = {
    "surfcli batch rows.csv --out runs/b --scheduler tcp://head:8786 --json":
        (2, ("head:8786",)),
}

REPO = Path(__file__).resolve().parents[1]
PCL = REPO.parent / "shared" / "data" / "pcl"


def _main(args: list[str]) -> tuple[int, str, str]:
    """``surfcli ARGS`` in this process; (exit code, stdout, stderr)."""
    import contextlib
    import io

    from surfcli.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(args)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def _ok(*args) -> str:
    code, out, err = _main([str(a) for a in args])
    assert code == 0, (args, err[-800:])
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from test_import import TOOL_T_CAM, write_bag, write_cloud_folder, write_tum

    from surfcli.geometry.transforms import look_at
    from surfcli.registration.synthetic import cluttered_scene, write_capture
    from surfcli.runs.frames import read_frame

    w = tmp_path_factory.mktemp("world")
    cwd = os.getcwd()
    os.chdir(w)
    try:
        _ok("sim", "scene", "cylinder", "--out", "scenes/cyl")
        _ok("sim", "phantom", "leg", "--out", "scenes/leg")
        _ok("sim", "phantom", "wound-pressure", "--out", "scenes/pu")
        _ok("sim", "phantom", "wound-venous", "--seed", "3", "--out", "scenes/wound")
        # runs/a: the leg's top frame, localized, its sweep and three views, registered
        _ok("capture", "runs/a", "--scene", "scenes/leg", "--pose", "0,0,0.55", "--name", "top")
        _ok("localize", "runs/a")
        _ok("capture", "runs/a", "--scene", "scenes/leg", "--trajectory",
            "runs/a/localize/sweep.json", "--name", "sweep")
        _ok("register", "runs/a", "--capture", "sweep")
        views = Path("views.json")
        views.write_text(json.dumps({
            "schema": "surfcli/trajectory@1", "frame": "scene",
            "poses": [{"index": i, "scene_T_cam": look_at((x, 0.02, 0.32), (0.02 * x, 0.0, 0.0),
                                                          (0, 1, 0)).tolist()}
                      for i, x in enumerate((-0.04, 0.0, 0.04))]}))
        # views for `register --method align`: the pressure wound's structured surface (the
        # leg's smooth skin, seen from three nearby views, is rightly refused as ambiguous)
        _ok("capture", "runs/a", "--scene", "scenes/pu", "--trajectory", views,
            "--name", "views")
        shutil.copytree("runs/a", "runs/demo")
        # eval's "cloud.ply": the venous wound's surface sampled, noisy and slightly moved
        from surfcli.rig.sim.scene import load_scene
        from surfcli.runs.clouds import Cloud, write_cloud

        scene = load_scene(Path("scenes/wound"))
        rng = np.random.default_rng(0)
        pts = _surface(scene, np.eye(4), seed=0, n=60_000)[0]
        pts = pts + rng.normal(0, 1e-4, pts.shape) + (0.001, -0.0005, 0.0)
        write_cloud(Path("cloud.ply"), Cloud(pts))
        # recordings to import (three frames of the cluttered scene, as in test_import)
        poses = np.stack([look_at((x, 0.02 * i, 0.32), (0.02 * x, 0.0, 0.0), (0, 1, 0))
                          for i, x in enumerate((-0.04, 0.0, 0.04))])
        cap = write_capture(w / "tmp_sim/run/captures/orig", cluttered_scene(), poses, "d435i",
                            seed=3, resolution="640x360")
        frames = [read_frame(cap / f"frame_{i:06d}.npz") for i in range(3)]
        write_tum(w / "rgbd_dataset_freiburg1_xyz", frames, poses)
        write_bag(w / "scan.bag", "ros1", frames, poses, "tf")
        write_bag(w / "scan.mcap", "mcap", frames, poses, "joints")
        write_cloud_folder(w / "phoxi_export", frames, poses, scale=1000.0, pose_file="json",
                           intrinsics=False)  # a scanner's PLY/PCD export, in millimetres
        Path("hand_eye.json").write_text(json.dumps({"tool_T_cam": TOOL_T_CAM.tolist(),
                                                     "robot": "ur5e"}))
        shutil.rmtree("tmp_sim")
        # the real captures the examples name
        for name, src in (("scene.pcd", "table_scene_mug_stereo_textured.pcd"),
                          ("bun0.pcd", "bun0.pcd"), ("bun4.pcd", "bun4.pcd")):
            if (PCL / src).is_file():
                os.symlink(PCL / src, name)
        Path("rows.csv").write_text("id,job,sleep_s\nr0,noop,0\nr1,noop,0\n")
        # runs/wound: a wound recording as nbv leaves it (nbv/final.ply), here the venous
        # wound's surface sampled with its colours (an NBV run takes minutes)
        _wound_run(Path("runs/wound"), scene, np.eye(4), seed=0)
        _wound_run(Path("runs/pu"), load_scene(Path("scenes/pu")), np.eye(4), seed=2,
                   n=150_000)
    finally:
        os.chdir(cwd)
    return w


def _surface(scene, T, seed: int, n: int):
    """(points, colours): ``scene``'s skin and wound sampled by area (``n`` points each, the
    colour of each point's triangle's first vertex), moved by ``T``."""
    from surfcli.geometry.sampling import sample_mesh_uniform

    pts, cols = [], []
    for m in scene.meshes:
        if m.role in ("subject", "wound"):
            p, tri = sample_mesh_uniform(m.vertices, m.triangles, n, seed=seed)
            pts.append(p @ T[:3, :3].T + T[:3, 3])
            cols.append(np.rint(m.vertex_colors[m.triangles[tri, 0]] * 255).astype(np.uint8))
    return np.concatenate(pts), np.concatenate(cols)


def _wound_run(run: Path, scene, T, seed: int, n: int = 400_000) -> None:
    """A run whose ``nbv/final.ply`` is ``_surface(scene, T, seed, n)``."""
    from surfcli.runs.clouds import Cloud, write_cloud
    from surfcli.runs.rundir import RunDir

    RunDir(run).ensure()
    (run / "nbv").mkdir()
    write_cloud(run / "nbv/final.ply", Cloud(*_surface(scene, T, seed, n)))


def _measured(w: Path, example: str) -> None:
    """What measure's --rim-file and --compare examples start from: the wound measured, its
    cloud and rim exported in millimetres; a second visit, the patient turned and moved."""
    from scipy.spatial.transform import Rotation

    from surfcli.rig.sim.scene import load_scene
    from surfcli.runs.clouds import Cloud, read_cloud, write_cloud

    if "--rim-file" in example:
        _ok("measure", "runs/wound")
        c = read_cloud(w / "runs/wound/nbv/final.ply")
        write_cloud(w / "scan.ply", Cloud(c.points * 1000.0, c.colors))
        rim = np.asarray(json.loads((w / "runs/wound/measure/rim.json").read_text())["points"])
        (w / "rim.txt").write_text("".join(f"{x:.4f} {y:.4f} {z:.4f}\n"
                                           for x, y, z in rim * 1000.0))
    if "--compare" in example:
        shutil.copytree(w / "runs/wound", w / "runs/visit1")
        _ok("measure", "runs/visit1")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
        T[:3, 3] = (0.03, -0.01, 0.005)
        _wound_run(w / "runs/visit2", load_scene(w / "scenes/wound"), T, seed=1)
        _ok("measure", "runs/visit2")


def _hardware(example: str, w: Path, monkeypatch, peer) -> None:
    """rig.json for a hardware example: the loopback controller and the simulator's camera
    over the scene the run's data come from, placed where the rig file says."""
    from test_hardware_jobs import nbv_rig_doc, rig_doc, sim_camera

    from surfcli.rig.sim.scene import load_scene

    cmd = example.split()[1]
    if cmd == "nbv":
        doc = nbv_rig_doc(peer.host, peer.script_port)
        scene = load_scene(w / "scenes/wound")
    elif cmd == "usplan":  # the probe's envelope (test_hardware_robot): a UR3e over the leg
        from test_hardware_robot import usplan_rig

        doc = usplan_rig(peer.host, peer.script_port)
        scene = load_scene(w / "scenes/leg")
    else:
        doc = rig_doc(peer.host, peer.script_port)
        scene = load_scene(w / "scenes/cyl")
    (w / "rig.json").write_text(json.dumps(doc))
    from surfcli.robot.rigfile import load_rig_file

    sim_camera(monkeypatch, scene, load_rig_file(w / "rig.json").base_T_scene)
    if cmd in ("optimize", "usplan"):
        # a run whose cylinder top frame is localized (and, for usplan, swept and registered)
        _ok("capture", "runs/b", "--scene", "scenes/cyl", "--pose", "0,0,0.45", "--name", "top")
        _ok("localize", "runs/b")
        if cmd == "usplan":
            _in_base_frame(w / "runs/a", w / "runs/b",
                           load_rig_file(w / "rig.json").base_T_scene)


def _given(example: str, w: Path) -> None:
    """The state each example assumes: capture and import start a run of their own, and a
    scene an example makes does not exist yet."""
    words = shlex.split(example.split(" | ")[0])
    if words[1] in ("capture", "import", "sim"):
        target = words[words.index("--out") + 1] if words[1] == "sim" else words[2]
        shutil.rmtree(w / target, ignore_errors=True)
    elif words[1] == "measure":
        _measured(w, example)
    elif "scenes/adult" in words:  # the adult leg as the sim phantom example makes it, localized
        _ok("sim", "phantom", "adult-leg", "--leg-length", "0.65", "--offset-x", "0.15",
            "--out", "scenes/adult")
        shutil.rmtree(w / "runs/a")
        _ok("capture", "runs/a", "--scene", "scenes/adult", "--pose", "0,0,0.55", "--name",
            "top")
        _ok("localize", "runs/a")
    elif words[1] == "scan" and "--resume" in words:  # a quick RUS scan to resume (done:
        # nothing to redo; test_scan.py kills scans mid-step and resumes them)
        _ok("scan", words[2], "--job", "rus", "--quick", "--seed", "0")
    elif words[1] == "batch" and words[2].startswith("recipes/"):
        (w / "recipes").symlink_to(REPO / "recipes")
    elif words[1] == "localize" and "--input" not in words and "--capture" not in words:
        for cap in (w / words[2] / "captures").iterdir():  # a run of one capture, the top frame
            if cap.name != "top":
                shutil.rmtree(cap)


def _in_base_frame(src: Path, dst: Path, base_T_scene) -> None:
    """``dst``: the run ``src`` as the hardware rig records it, every cloud in the robot's
    base frame (the frame a hardware capture's poses are in), so the probe plan is made for
    the arm where the rig file places it."""
    from surfcli.runs.clouds import read_cloud, write_cloud

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    R, t = base_T_scene[:3, :3], base_T_scene[:3, 3]
    for ply in (dst / "register").rglob("*.ply"):
        c = read_cloud(ply)
        c.points = c.points @ R.T + t
        if c.normals is not None:
            c.normals = c.normals @ R.T
        write_cloud(ply, c)


def _substitute(example: str) -> str:
    """``"$(surfcli ...)"`` replaced by that command's stdout."""
    def one(m):
        return shlex.quote(_ok(*shlex.split(m.group(1))[1:]).strip())
    return re.sub(r'"\$\((surfcli [^)]*)\)"', one, example)


def _jq(filt: str, out: str) -> None:
    if shutil.which("jq"):
        r = subprocess.run(["jq", "-e", filt], input=out, capture_output=True, text=True)
        assert r.returncode == 0, f"jq -e {filt} on {out[:400]!r}: {r.stderr}"
    else:  # a path filter .a.b without jq
        v = json.loads(out)
        for k in filt.strip(".").split("."):
            v = v[k]
        assert v not in (None, False), filt


# Examples that fail today, with the reason; each is a defect to mend, not an expectation.
KNOWN: dict[str, str] = {}

def _tier(ex: str) -> list:
    if ALL:
        return []
    if ex in EXPENSIVE:
        return [pytest.mark.skip(reason=f"expensive ({EXPENSIVE[ex]}): SURFCLI_EXAMPLES=all")]
    if ex in REPEATS:
        return [pytest.mark.skip(reason=f"CI runs {REPEATS[ex]}: SURFCLI_EXAMPLES=all")]
    if ex in SECONDS:
        return [pytest.mark.skip(reason=f"seconds; CI covers it in {SECONDS[ex]}: "
                                        "SURFCLI_EXAMPLES=all")]
    return []


CASES = [pytest.param(ex, id=ex, marks=[pytest.mark.slow] + _tier(ex) + (
    [pytest.mark.xfail(reason=KNOWN[ex], strict=True)] if ex in KNOWN else []))
    for _, ex in EXAMPLES]


@pytest.mark.parametrize("example", CASES)
def test_help_example_runs(example, world, tmp_path, monkeypatch):
    if ("bun0.pcd" in example or "scene.pcd" in example) and not PCL.is_dir():
        pytest.skip(f"real captures not present in {PCL}")
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    monkeypatch.chdir(w)
    if "--rig hardware" in example:
        pytest.importorskip("rtde_receive")
        import rtde_peer

        peer = rtde_peer.start_peer(model="ur3e" if example.split()[1] == "usplan" else "ur5e")
        request_finalizer = peer.stop
    else:
        peer, request_finalizer = None, None
    try:
        _given(example, w)
        if peer is not None:
            _hardware(example, w, monkeypatch, peer)
        line = _substitute(example)
        cmd, _, filt = line.partition(" | ")
        words = shlex.split(cmd)
        if "--tool-T-cam" in words:  # the example's rig.json carries the hand-eye
            (w / "rig.json").write_text((w / "hand_eye.json").read_text())
        code, out, err = _main(words[1:])
        if example in FAILS:
            want, words_ = FAILS[example]
            assert code == want, (code, err[-800:])
            msg = json.loads(out)["error"] if "--json" in words else err
            assert all(s in msg for s in words_), msg
            return
        assert code == 0, f"exit {code}: {err[-1200:]}"
        if "--json" in words:
            json.loads(out)
        if filt:
            _jq(filt.replace("jq ", "", 1).strip(), out)
    finally:
        if request_finalizer:
            request_finalizer()
