"""The standard 3D Gaussian Splatting PLY file (Kerbl et al. 2023's ``point_cloud.ply``).

One ``vertex`` element, binary little-endian float32 properties in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3(M-1)-1}
    opacity  scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3

with the *pre-activation* values the 3DGS viewers expect: ``opacity`` is the logit
(the viewer applies a sigmoid), ``scale_i`` the natural log of the standard deviation
(the viewer applies exp), ``rot`` the quaternion ``(w, x, y, z)`` (unnormalised is
fine: viewers normalise), ``f_dc`` the degree-0 SH coefficient (colour =
``0.5 + C0 · f_dc``), normals zero. ``f_rest`` holds the higher SH bands channel-major,
as the reference implementation writes ``features_rest.transpose(1, 2).flatten(1)``:
``f_rest_{c (M-1) + j} = sh[:, 1 + j, c]`` for channel ``c`` and coefficient ``j``.

Means are in the reconstruction's world frame. Only live Gaussians are written.
NumPy only (no plyfile needed); the reader accepts any property order and ascii or
binary files as written by common tools, and ignores extra properties.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # jax is imported only when a PLY is read or written
    from jaxrig.gaussians import Gaussians

__all__ = ["PlyError", "ply_property_names", "read_ply", "write_ply"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class PlyError(ValueError):
    """A PLY file that is not a 3DGS vertex file (the message names the file)."""


def ply_property_names(sh_degree: int) -> list[str]:
    """The property names in file order for SH degree ``sh_degree``."""
    from jaxrig.gaussians import num_sh_coeffs

    rest = 3 * (num_sh_coeffs(sh_degree) - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_ply(path: str | os.PathLike, gaussians: Gaussians) -> int:
    """Write the live Gaussians to ``path`` (atomically: a temp file then rename).

    Returns the number of vertices written.
    """
    from jaxrig.gaussians import sh_degree_of

    alive = np.asarray(gaussians.alive, bool)
    means = np.asarray(gaussians.means, np.float32)[alive]
    n = means.shape[0]
    sh = np.asarray(gaussians.sh, np.float32)[alive]  # [n, M, 3]
    m = sh.shape[1]
    degree = sh_degree_of(m)
    rest = np.transpose(sh[:, 1:, :], (0, 2, 1)).reshape(n, 3 * (m - 1))
    cols = [means, np.zeros((n, 3), np.float32), sh[:, 0, :], rest,
            np.asarray(gaussians.opacity_logits, np.float32)[alive][:, None],
            np.asarray(gaussians.log_scales, np.float32)[alive],
            np.asarray(gaussians.quats, np.float32)[alive]]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")
    names = ply_property_names(degree)
    assert data.shape[1] == len(names)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {p}" for p in names]
    header += ["end_header"]
    path = os.fspath(path)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
    os.replace(tmp, path)
    return n


def _parse_header(f, path: str):
    first = f.readline().strip()
    if first != b"ply":
        raise PlyError(f"{path}: not a PLY file (first line {first[:20]!r})")
    fmt, elements, cur = None, [], None
    while True:
        line = f.readline()
        if not line:
            raise PlyError(f"{path}: truncated header (no end_header)")
        parts = line.decode("ascii", "replace").split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            cur = {"name": parts[1], "count": int(parts[2]), "props": []}
            elements.append(cur)
        elif parts[0] == "property":
            if cur is None:
                raise PlyError(f"{path}: property before any element")
            if parts[1] == "list":
                cur["props"].append((parts[-1], None))
            else:
                if parts[1] not in _TYPES:
                    raise PlyError(f"{path}: unknown property type {parts[1]}")
                cur["props"].append((parts[2], _TYPES[parts[1]]))
        elif parts[0] == "end_header":
            break
    return fmt, elements


def read_ply(path: str | os.PathLike, capacity: int | None = None) -> Gaussians:
    """Read a 3DGS PLY into `Gaussians` (all alive; padded with dead slots to ``capacity``).

    Raises `PlyError` naming the file when it is not a vertex file with the 3DGS
    properties (x, y, z, f_dc_*, opacity, scale_*, rot_*; f_rest_* optional).
    """
    from jaxrig.gaussians import Gaussians, sh_degree_of

    path = os.fspath(path)
    with open(path, "rb") as f:
        fmt, elements = _parse_header(f, path)
        if not elements or elements[0]["name"] != "vertex":
            raise PlyError(f"{path}: the first element must be 'vertex'")
        v = elements[0]
        if any(t is None for _, t in v["props"]):
            raise PlyError(f"{path}: list properties in the vertex element are not supported")
        n = v["count"]
        if fmt == "ascii":
            rows = np.loadtxt(f, dtype=np.float64, max_rows=n, ndmin=2)
            if rows.shape[0] != n:
                raise PlyError(f"{path}: expected {n} vertices, read {rows.shape[0]}")
            table = {name: rows[:, i] for i, (name, _) in enumerate(v["props"])}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            end = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(name, end + t) for name, t in v["props"]])
            buf = f.read(n * dt.itemsize)
            if len(buf) != n * dt.itemsize:
                raise PlyError(f"{path}: truncated data ({len(buf)} of {n * dt.itemsize} bytes)")
            arr = np.frombuffer(buf, dtype=dt)
            table = {name: arr[name] for name in dt.names}
        else:
            raise PlyError(f"{path}: unsupported format {fmt!r}")
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [p for p in need if p not in table]
    if missing:
        raise PlyError(f"{path}: not a 3DGS PLY, missing properties {missing}")
    n_rest = sum(1 for p in table if p.startswith("f_rest_"))
    if n_rest % 3:
        raise PlyError(f"{path}: {n_rest} f_rest_* properties is not a multiple of 3")
    m = 1 + n_rest // 3
    sh_degree_of(m)  # validates

    def col(*names):
        return np.stack([np.asarray(table[p], np.float32) for p in names], axis=1)

    sh = np.zeros((n, m, 3), np.float32)
    sh[:, 0, :] = col("f_dc_0", "f_dc_1", "f_dc_2")
    if m > 1:
        rest = col(*[f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, m - 1)
        sh[:, 1:, :] = np.transpose(rest, (0, 2, 1))
    cap = n if capacity is None else int(capacity)
    if cap < n:
        raise PlyError(f"{path}: {n} Gaussians do not fit capacity {cap}")

    def pad(a, fill=0.0):
        out = np.full((cap,) + a.shape[1:], fill, a.dtype)
        out[:n] = a
        return out

    import jax.numpy as jnp

    quats = pad(col("rot_0", "rot_1", "rot_2", "rot_3"))
    quats[n:, 0] = 1.0
    return Gaussians(
        means=jnp.asarray(pad(col("x", "y", "z"))),
        log_scales=jnp.asarray(pad(col("scale_0", "scale_1", "scale_2"))),
        quats=jnp.asarray(quats),
        opacity_logits=jnp.asarray(pad(np.asarray(table["opacity"], np.float32))),
        sh=jnp.asarray(pad(sh)),
        alive=jnp.asarray(np.arange(cap) < n),
    )
