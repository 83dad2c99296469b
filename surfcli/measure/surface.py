"""Reading the recorded wound: a cloud file, or a mesh file sampled into a cloud."""

from __future__ import annotations

MESH_SUFFIXES = (".obj", ".stl", ".off", ".glb", ".gltf")
"""Always meshes; a ``.ply`` is a mesh when it has faces."""


def read_surface(path, units: str = "m", spacing_mm: float = 0.5, seed: int = 0):
    """Points, colours (or None), per-point attributes and ``"cloud"``/``"mesh"`` of a cloud
    file or a mesh file (sampled uniformly by area at ``spacing_mm``, colours interpolated).

    Raises
    ------
    InputError
        Missing, unreadable or empty file, a unit that does not fit the data.
    """
    from pathlib import Path

    import numpy as np

    from surfcli.errors import InputError
    from surfcli.runs.clouds import UNITS, Cloud, check_cloud, read_cloud

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    is_mesh = suffix in MESH_SUFFIXES or (suffix == ".ply" and _ply_has_faces(path))
    if not is_mesh:
        c = read_cloud(path, min_points=100, units=units)
        return c.points, c.colors, c.attributes, "cloud"
    import open3d as o3d

    from surfcli.stdio import native_stdout_to_stderr

    if suffix == ".ply":
        from surfcli.runs.ply import check_ply

        check_ply(path)
    with native_stdout_to_stderr():
        mesh = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(mesh.vertices, float) * UNITS.get(units, 1.0)
    T = np.asarray(mesh.triangles, np.int64)
    if len(V) == 0 or len(T) == 0:
        raise InputError(f"{path}: no triangles in the mesh")
    if not np.all(np.isfinite(V)):
        raise InputError(f"{path}: mesh has non-finite vertices")
    cols = np.asarray(mesh.vertex_colors, float) if mesh.has_vertex_colors() else None
    tri = V[T]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if not total > 0:
        raise InputError(f"{path}: the mesh has no area")
    n = int(min(3_000_000, max(1000, np.ceil(total / (spacing_mm / 1000) ** 2))))
    rng = np.random.default_rng(seed)
    k = rng.choice(len(T), n, p=area / total)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.column_stack((1 - r1, r1 * (1 - r2), r1 * r2))
    pts = np.einsum("nk,nkd->nd", w, tri[k])
    col = None if cols is None else np.einsum("nk,nkd->nd", w, cols[T[k]])
    c = check_cloud(Cloud(pts, col), str(path), 100, "m")
    return c.points, c.colors, {}, "mesh"


def _ply_has_faces(path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.find(b"end_header")
    for line in head[:end if end >= 0 else None].decode("ascii", "replace").splitlines():
        w = line.split()
        if len(w) >= 3 and w[0] == "element" and w[1] == "face":
            try:
                return int(w[2]) > 0
            except ValueError:
                return False
    return False
