"""Run-directory readers and writers: round trips through independent readers, and every
malformed input gives an InputError."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from surfcli.errors import InputError, SchemaError
from surfcli.runs.frame import Frame
from surfcli.runs.atomic import atomic_open
from surfcli.runs.clouds import Cloud, read_cloud, write_cloud
from surfcli.runs.frames import read_frame, write_frame
from surfcli.runs.jsonio import matrix4, read_json, write_json
from surfcli.runs.rundir import RunDir, sha256_file


def _frame(rng, h=48, w=64) -> Frame:
    depth = rng.uniform(0.2, 1.5, (h, w)).astype(np.float32)
    depth[::7, ::5] = 0
    pose = np.eye(4)
    pose[:3, 3] = [0.1, -0.2, 0.5]
    return Frame(depth_m=depth, color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                 K=np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]]), base_T_cam=pose,
                 base_T_cam_true=np.eye(4), sensor="d435i", timestamp=1.5, index=3,
                 joints=np.arange(6) * 0.1)


# -- atomic writes -----------------------------------------------------------------------

def test_atomic_write_failure_leaves_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as fh:
            fh.write("new, half written")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


# -- JSON --------------------------------------------------------------------------------

def test_json_round_trip_and_schema_checks(tmp_path):
    p = write_json(tmp_path / "x.json", "thing", 2, {"a": np.arange(3), "b": float("nan")})
    doc = json.loads(p.read_text())  # an independent reader
    assert doc == {"schema": "surfcli/thing@2", "a": [0, 1, 2], "b": None}
    assert read_json(p, "thing", 2)["a"] == [0, 1, 2]
    with pytest.raises(SchemaError, match="version 2 of 'thing'.*reads version 3"):
        read_json(p, "thing", 3)
    with pytest.raises(SchemaError, match="expected schema 'surfcli/other@2'"):
        read_json(p, "other", 2)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_json(bad, "thing", 2)
    with pytest.raises(InputError, match="no such file"):
        read_json(tmp_path / "missing.json", "thing", 2)
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="expected a JSON object"):
        read_json(tmp_path / "list.json", "thing", 2)


def test_matrix4_rejects_non_rigid():
    assert np.allclose(matrix4(np.eye(4).tolist(), "m"), np.eye(4))
    with pytest.raises(InputError, match="4x4"):
        matrix4([[1, 2], [3, 4]], "m")
    scaled = np.eye(4)
    scaled[0, 0] = 2
    with pytest.raises(InputError, match="rotation"):
        matrix4(scaled, "m")
    with pytest.raises(InputError, match="last row"):
        matrix4(np.ones((4, 4)), "m")


# -- frames ------------------------------------------------------------------------------

def test_frame_round_trip_through_plain_numpy(tmp_path, rng):
    f = _frame(rng)
    p = write_frame(tmp_path / "f.npz", f, depth_scale=1e-4, color_codec="raw")
    with np.load(p) as z:  # independent reader: plain numpy
        depth = z["depth"].astype(np.float64) * float(z["depth_scale"])
        assert z["depth"].dtype == np.uint16
        assert np.allclose(z["base_T_cam"], f.base_T_cam)
        assert np.array_equal(z["color"], f.color)
        assert json.loads(str(z["meta"]))["schema"] == "surfcli/frame@1"
    assert np.max(np.abs(depth - f.depth_m)) <= 0.5e-4 + 1e-7
    assert np.array_equal(depth == 0, f.depth_m == 0)
    g = read_frame(p)
    assert g.sensor == "d435i" and g.index == 3 and g.timestamp == 1.5
    assert np.allclose(g.joints, f.joints) and np.allclose(g.base_T_cam_true, np.eye(4))
    assert np.max(np.abs(g.depth_m - f.depth_m)) <= 0.5e-4 + 1e-6


def test_jpeg_colour_is_close_and_smaller(tmp_path, rng):
    f = _frame(rng, 96, 128)
    yy, xx = np.mgrid[0:96, 0:128]
    f.color = np.stack([xx * 2, yy * 2, np.full_like(xx, 128)], -1).astype(np.uint8)
    raw = write_frame(tmp_path / "r.npz", f, color_codec="raw")
    jpg = write_frame(tmp_path / "j.npz", f)
    g = read_frame(jpg)
    assert g.color.shape == f.color.shape
    assert np.mean(np.abs(g.color.astype(int) - f.color)) < 2.0
    assert jpg.stat().st_size < raw.stat().st_size
    with pytest.raises(InputError, match="valid: jpeg, raw"):
        write_frame(tmp_path / "x.npz", f, color_codec="png")


def test_zstd_depth_frame_reads_back_the_same(tmp_path, rng):
    f = _frame(rng)
    a = read_frame(write_frame(tmp_path / "d.npz", f, color_codec="raw"))
    p = write_frame(tmp_path / "z.npz", f, color_codec="raw", depth_codec="zstd")
    b = read_frame(p)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.color, b.color)
    assert b.index == 3 and np.allclose(b.joints, f.joints)
    with np.load(p) as z:  # still an NPZ; depth is the zstd bytes, schema frame@2
        assert "depth" not in z.files and z["depth_zstd"].dtype == np.uint8
        meta = json.loads(str(z["meta"]))
        assert meta["schema"] == "surfcli/frame@2" and meta["depth_shape"] == [48, 64]
    # 16-bit depth handed over as it is gives the same file as quantising depth_m
    units = np.rint(f.depth_m / 1e-4).astype(np.uint16)
    q = write_frame(tmp_path / "u.npz", f, color_codec="raw", depth_codec="zstd",
                    depth_units=units)
    assert q.read_bytes() == p.read_bytes()
    with pytest.raises(InputError, match="valid: deflate, zstd"):
        write_frame(tmp_path / "x.npz", f, depth_codec="lz4")


def _zstd_frame_with(tmp_path, rng, **replace):
    p = write_frame(tmp_path / "z.npz", _frame(rng), depth_codec="zstd")
    with np.load(p, allow_pickle=False) as z:
        arr = {k: z[k] for k in z.files}
    meta = json.loads(str(arr["meta"]))
    meta.update(replace.pop("meta", {}))
    arr["meta"] = np.array(json.dumps(meta))
    arr.update(replace)
    np.savez(p, **arr)
    return p


@pytest.mark.parametrize("replace,words", [
    ({"depth_zstd": np.frombuffer(b"not zstd at all", np.uint8)}, "corrupt"),
    ({"meta": {"depth_shape": [48, 65]}}, "needs 6240"),
    ({"meta": {"depth_shape": [48]}}, "depth_shape"),
    ({"meta": {"schema": "surfcli/frame@1"}}, "needs schema frame@2"),
    ({"depth_zstd": np.zeros(4, np.float64)}, "uint8")])
def test_malformed_zstd_depth_is_refused(tmp_path, rng, replace, words):
    with pytest.raises(InputError, match=words):
        read_frame(_zstd_frame_with(tmp_path, rng, **replace))


def test_damaged_zstd_frame_bytes_are_input_errors(tmp_path, rng):
    """Truncations and flipped bytes anywhere in a zstd frame file: each read either gives
    a frame or an InputError, never another exception."""
    data = write_frame(tmp_path / "z.npz", _frame(rng, 24, 32), depth_codec="zstd",
                       color_codec="raw").read_bytes()
    damaged = [data[:n] for n in rng.integers(1, len(data), 20)]
    for pos in rng.integers(0, len(data), 40):
        b = bytearray(data)
        b[pos] ^= 0xFF
        damaged.append(bytes(b))
    for k, blob in enumerate(damaged):
        p = tmp_path / f"d{k}.npz"
        p.write_bytes(blob)
        try:
            read_frame(p)
        except InputError:
            pass


def test_frame_written_by_an_earlier_version_still_reads():
    """tests/data/frame_v1_main.npz: written by surfcli's write_frame before Zstandard depth
    (deflated uint16 depth in 0.1 mm, JPEG colour) from depth 0.3 m + 1 mm per row and
    column (0 at the corner), colour (16 x, 20 y, 90)."""
    from pathlib import Path

    f = read_frame(Path(__file__).parent / "data" / "frame_v1_main.npz")
    yy, xx = np.mgrid[0:12, 0:16]
    depth = 0.3 + 0.001 * (yy + xx)
    depth[0, 0] = 0
    assert np.max(np.abs(f.depth_m - depth)) <= 0.5e-4 + 1e-6
    colour = np.stack([xx * 16, yy * 20, np.full_like(xx, 90)], -1)
    assert np.mean(np.abs(f.color.astype(int) - colour)) < 3
    assert f.index == 7 and f.timestamp == 1.25 and f.sensor == "d435i"
    assert np.allclose(f.base_T_cam[:3, 3], [0.1, -0.2, 0.5])


@pytest.mark.parametrize("array, version", [
    (np.arange(12, dtype="<f4").reshape(3, 4), (1, 0)),
    (np.asfortranarray(np.arange(24, dtype=">i8").reshape(2, 3, 4)), (1, 0)),
    (np.float64(1e-4), (1, 0)),
    (np.array(json.dumps({"schema": "surfcli/frame@1", "é": 1})), (3, 0)),
    (np.zeros((0, 3), np.uint8), (2, 0)),
    (np.ones(5, bool), (1, 0)),
    (np.zeros(2, dtype=[("x", "<f4"), ("y", "<u2")]), (1, 0)),  # numpy's parser, locked
])
def test_npy_members_read_as_numpy_reads_them(array, version):
    import io

    from surfcli.runs.frames import _npy_array

    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(array), version=version)
    got = _npy_array(buf.getvalue())
    want = np.load(io.BytesIO(buf.getvalue()))
    assert got.dtype == want.dtype and got.shape == want.shape
    assert got.flags.writeable and np.array_equal(got, want)
    assert np.isfortran(got) == np.isfortran(want)
    obj = io.BytesIO()
    np.lib.format.write_array(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError):  # object arrays: refused as np.load(allow_pickle=False)
        _npy_array(obj.getvalue())
    with pytest.raises(ValueError):  # a member that is not .npy
        _npy_array(b"not an npy file at all")


def test_frames_read_in_threads_build_no_ast(tmp_path, rng, monkeypatch):
    """numpy parses .npy headers with ast.literal_eval, which two threads must not do at once
    on CPython 3.11 (SystemError "AST constructor recursion depth mismatch"); the reader
    threads of iter_frames parse them without it."""
    import ast

    from surfcli.registration.composite import iter_frames

    files = [write_frame(tmp_path / f"f{i}.npz", _frame(rng)) for i in range(6)]
    calls = []
    real = ast.literal_eval
    monkeypatch.setattr(ast, "literal_eval", lambda *a, **k: calls.append(1) or real(*a, **k))
    frames = list(iter_frames(files, workers=2))
    assert [f.index for f in frames] == [3] * 6 and calls == []
    np.load(files[0])["K"]  # the spy sees numpy's own reader
    assert calls


def test_frame_points_back_project_a_known_pixel(rng):
    f = _frame(rng)
    f.depth_m[:] = 0
    f.depth_m[10, 20] = 2.0
    pts, col = f.points_cam()
    fx, cx, cy = f.K[0, 0], f.K[0, 2], f.K[1, 2]
    assert np.allclose(pts, [[(20 - cx) * 2 / fx, (10 - cy) * 2 / fx, 2.0]])
    pb, _ = f.points_base()
    assert np.allclose(pb, pts + [0.1, -0.2, 0.5])


def test_truncated_frame_is_refused(tmp_path, rng):
    p = write_frame(tmp_path / "f.npz", _frame(rng))
    data = p.read_bytes()
    (tmp_path / "t.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_frame(tmp_path / "t.npz")


def test_frame_in_millimetres_is_refused(tmp_path, rng):
    f = _frame(rng)
    arrays = {"depth": (f.depth_m * 1000).astype(np.float32), "depth_scale": np.float64(1.0),
              "color": f.color, "K": f.K, "base_T_cam": f.base_T_cam,
              "meta": np.array(json.dumps({"schema": "surfcli/frame@1"}))}
    np.savez(tmp_path / "mm.npz", **arrays)
    with pytest.raises(InputError, match="looks like millimetres"):
        read_frame(tmp_path / "mm.npz")


def test_frame_missing_keys_and_wrong_schema(tmp_path, rng):
    f = _frame(rng)
    np.savez(tmp_path / "k.npz", depth=np.zeros((2, 2), np.uint16))
    with pytest.raises(InputError, match="lacks"):
        read_frame(tmp_path / "k.npz")
    p = write_frame(tmp_path / "f.npz", f)
    with zipfile.ZipFile(p) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    import io
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(json.dumps({"schema": "surfcli/frame@9"})))
    entries["meta.npy"] = buf.getvalue()
    with zipfile.ZipFile(tmp_path / "v.npz", "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)
    with pytest.raises(SchemaError, match="frame@9"):
        read_frame(tmp_path / "v.npz")
    with pytest.raises(InputError, match="no such frame"):
        read_frame(tmp_path / "nope.npz")


# -- clouds ------------------------------------------------------------------------------

def test_cloud_ply_round_trip_through_open3d(tmp_path, rng):
    import open3d as o3d

    pts = rng.uniform(-1, 1, (500, 3))
    cols = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    labels = rng.integers(0, 5, 500)
    c = Cloud(pts, cols, attributes={"label": labels, "count": rng.uniform(1, 9, 500)})
    p = write_cloud(tmp_path / "c.ply", c)
    legacy = o3d.io.read_point_cloud(str(p))  # independent reader (legacy Open3D API)
    assert np.allclose(np.asarray(legacy.points), pts)
    assert np.allclose(np.asarray(legacy.colors) * 255, cols, atol=0.5)
    back = read_cloud(p)
    assert np.array_equal(back.attributes["label"], labels)
    assert np.allclose(back.attributes["count"], c.attributes["count"], atol=1e-5)
    assert np.array_equal(back.colors, cols)


@pytest.mark.parametrize("case", ["empty_file", "nan_cloud", "millimetres", "unsupported",
                                  "missing", "no_points_npz", "garbage_ply"])
def test_bad_clouds_are_refused(tmp_path, case):
    if case == "empty_file":
        p = tmp_path / "e.ply"
        p.write_bytes(b"")
        msg = "empty"
    elif case == "nan_cloud":
        p = write_cloud(tmp_path / "n.npz", Cloud(np.full((10, 3), np.nan)))
        msg = "every point is NaN"
    elif case == "millimetres":
        p = write_cloud(tmp_path / "mm.ply", Cloud(np.random.default_rng(0).uniform(0, 800,
                                                                                    (100, 3))))
        msg = "millimetres"
    elif case == "unsupported":
        p = tmp_path / "c.las"
        p.write_bytes(b"x")
        msg = "supported: .npz, .pcd, .ply"
    elif case == "missing":
        p = tmp_path / "gone.ply"
        msg = "no such file"
    elif case == "no_points_npz":
        p = tmp_path / "x.npz"
        np.savez(p, foo=np.zeros(3))
        msg = "needs a 'points'"
    else:
        p = tmp_path / "g.ply"
        p.write_bytes(b"this is not a ply file at all\n" * 10)
        msg = "(no points|cannot read|not a PLY file)"
    with pytest.raises(InputError, match=msg):
        read_cloud(p)


def test_real_organized_pcd_drops_nan_pixels():
    from conftest import needs_pcl

    c = read_cloud(needs_pcl("table_scene_mug_stereo_textured.pcd"))
    # The data README counts 209,280 valid points of the 640x480 grid.
    assert len(c) == 209_280
    assert c.colors is not None and np.all(np.isfinite(c.points))


# -- run directory and manifest ----------------------------------------------------------

def test_manifest_records_success_and_failure(tmp_path):
    run = RunDir(tmp_path / "run").ensure()
    out = run.stage_dir("demo") / "r.json"
    with run.record("demo", {"k": 1}, seed=7, argv=["surfcli", "demo"]) as rec:
        write_json(out, "result", 1, {"v": 1})
        rec.output(out)
    with pytest.raises(InputError):
        with run.record("demo", {}, seed=8, argv=["surfcli", "demo", "--bad"]):
            raise InputError("bad thing")
    doc = json.loads(run.manifest_path.read_text())
    assert doc["schema"] == "surfcli/run@1"
    ok, failed = doc["commands"]
    assert ok["exit_status"] == 0 and ok["seed"] == 7 and ok["config"] == {"k": 1}
    assert ok["outputs"] == [{"path": "demo/r.json", "sha256": sha256_file(out)}]
    assert failed["exit_status"] == 2 and "bad thing" in failed["error"]
    assert out.exists()  # a failed command loses nothing


def test_foreign_directory_is_not_taken_over(tmp_path):
    (tmp_path / "thesis.docx").write_text("precious")
    with pytest.raises(InputError, match="not a surfcli run directory"):
        RunDir(tmp_path).ensure()
    assert (tmp_path / "thesis.docx").read_text() == "precious"
    with pytest.raises(InputError, match="invalid capture name"):
        RunDir(tmp_path / "r").capture_dir("../escape")


def test_atomic_writes_get_the_umask_mode_not_mkstemps_0600(tmp_path):
    import os

    from surfcli.runs.atomic import write_text

    old = os.umask(0o022)
    try:
        write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644


def test_a_signal_during_compiled_code_is_an_interrupt(tmp_path):
    """numba boxes its results after a signal handler ran: the interrupt arrives as a
    SystemError caused by it. The manifest records an interruption and the interrupt is
    re-raised as itself."""
    import pytest as _pytest

    from surfcli.errors import interrupt_in
    from surfcli.runs.rundir import RunDir

    class Stop(KeyboardInterrupt):
        pass

    def compiled():
        try:
            raise Stop("signal SIGTERM")
        except Stop as ki:
            raise SystemError("CPUDispatcher returned a result with an exception set") from ki

    with _pytest.raises(SystemError) as info:
        compiled()
    assert isinstance(interrupt_in(info.value), Stop)
    assert interrupt_in(SystemError("plain")) is None and interrupt_in(ValueError()) is None
    run = RunDir(tmp_path / "run")
    with _pytest.raises(Stop):
        with run.record("capture"):
            compiled()
    rec = run.read_manifest()["commands"][-1]
    assert rec["exit_status"] == 130 and rec["error"] == "interrupted", rec


def test_choose_capture_prefers_the_only_registered_capture(tmp_path):
    from surfcli.errors import InputError
    from surfcli.runs.rundir import RunDir

    run = RunDir(tmp_path / "run").ensure()
    for name in ("final", "optimize_000", "top"):
        (tmp_path / f"run/captures/{name}").mkdir(parents=True)
        (tmp_path / f"run/captures/{name}/trajectory.json").write_text("{}")
    with pytest.raises(InputError, match="3 captures"):
        run.choose_capture(None)
    with pytest.raises(InputError, match="3 captures"):  # none registered yet
        run.choose_capture(None, registered=True)
    (tmp_path / "run/register/final").mkdir(parents=True)
    assert run.choose_capture(None, registered=True) == "final"
    assert run.choose_capture("top", registered=True) == "top"
    (tmp_path / "run/register/top").mkdir()
    with pytest.raises(InputError, match="3 captures"):  # two registered: the user chooses
        run.choose_capture(None, registered=True)


@pytest.mark.parametrize("data", ["binary", "binary_compressed", "ascii"])
def test_pcd_header_declaring_more_points_than_the_file_holds_is_refused(cli, tmp_path, rng,
                                                                         data):
    """A PCD of 10 points whose header declares 100 million: refused from the header and the
    file's size, before anything is allocated (Open3D would ask for 1.2 GB); through the CLI
    one line naming the file and the counts, exit 2, no run written. The file as written
    reads back."""
    import open3d as o3d

    pts = rng.normal(size=(10, 3))
    good = tmp_path / f"{data}.pcd"
    o3d.io.write_point_cloud(str(good), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)),
                             write_ascii=data == "ascii", compressed=data == "binary_compressed")
    assert np.allclose(read_cloud(good).points, pts, atol=1e-6)
    raw = good.read_bytes()
    assert b"\nWIDTH 10\n" in raw and b"\nPOINTS 10\n" in raw
    bad = tmp_path / f"{data}_big.pcd"
    bad.write_bytes(raw.replace(b"\nWIDTH 10\n", b"\nWIDTH 100000000\n")
                    .replace(b"\nPOINTS 10\n", b"\nPOINTS 100000000\n"))
    with pytest.raises(InputError, match="declares 100000000 points"):
        read_cloud(bad)
    r = cli("localize", tmp_path / "run", "--input", bad)
    assert r.code == 2, r
    assert str(bad) in r.err and "100000000" in r.err and "Traceback" not in r.err
    assert len(r.err.strip().splitlines()) <= 2  # the error line, and a hint at most
    assert not (tmp_path / "run" / "run.json").exists()


def test_pcd_header_with_points_unequal_to_width_times_height_is_refused(tmp_path):
    p = tmp_path / "c.pcd"
    p.write_bytes(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                  b"COUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\n"
                  b"DATA ascii\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(InputError, match="POINTS 4 but WIDTH x HEIGHT 3 x 1 = 3"):
        read_cloud(p)
