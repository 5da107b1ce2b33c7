"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line.

jaxrig writes ``world_from_cam`` poses (camera centre and orientation in the
world frame, OpenCV camera axes), as evo and the TUM RGB-D tools expect. Lines
starting with ``#`` and blank lines are ignored.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = ["TumTrajectory", "TrajectoryFormatError", "read_tum", "write_tum"]


class TrajectoryFormatError(ValueError):
    """A trajectory file could not be parsed; the message names the file and line."""


@dataclass(frozen=True)
class TumTrajectory:
    """A timestamped trajectory held in NumPy (host side).

    Attributes:
      timestamps: ``[N]`` float64 seconds, strictly increasing after reading.
      positions: ``[N, 3]`` float64, camera centres in the world frame.
      quats_xyzw: ``[N, 4]`` float64 unit quaternions of ``world_from_cam``
        rotations, scalar last (TUM order).
    """

    timestamps: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    def rotations(self) -> np.ndarray:
        """``[N, 3, 3]`` rotation matrices of ``world_from_cam``."""
        return quat_xyzw_to_matrix(self.quats_xyzw)

    def matrices(self) -> np.ndarray:
        """``[N, 4, 4]`` homogeneous ``world_from_cam`` matrices."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = self.rotations()
        out[:, :3, 3] = self.positions
        return out

    @classmethod
    def from_matrices(cls, timestamps, world_from_cam) -> TumTrajectory:
        """Build from ``[N]`` timestamps and ``[N, 4, 4]`` (or ``[N, 3, 4]``) matrices."""
        world_from_cam = np.asarray(world_from_cam, np.float64)
        return cls(
            np.asarray(timestamps, np.float64),
            world_from_cam[:, :3, 3].copy(),
            matrix_to_quat_xyzw(world_from_cam[:, :3, :3]),
        )


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` quaternions (x, y, z, w; normalised here) to ``[..., 3, 3]`` matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrices to ``[..., 4]`` unit quaternions (x, y, z, w), w >= 0."""
    R = np.asarray(R, np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        # Shepperd's method: pick the largest diagonal combination for stability.
        t = np.trace(m)
        cands = np.array([t, m[0, 0], m[1, 1], m[2, 2]])
        k = int(np.argmax(cands))
        if k == 0:
            s = np.sqrt(1.0 + t) * 2
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
        elif k == 1:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif k == 2:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
        q = np.asarray(q)
        q = q / np.linalg.norm(q)
        out[i] = q if q[3] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def read_tum(path: str | os.PathLike) -> TumTrajectory:
    """Read a TUM file. Raises `TrajectoryFormatError` naming the file and line number.

    Rows are sorted by timestamp; duplicate timestamps are an error.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"trajectory file not found: {path}")
    rows, linenos = [], []
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise TrajectoryFormatError(
                    f"{path}:{lineno}: expected 8 values 't tx ty tz qx qy qz qw', "
                    f"got {len(parts)}: {s!r}"
                )
            try:
                vals = [float(p) for p in parts]
            except ValueError as e:
                raise TrajectoryFormatError(f"{path}:{lineno}: not a number ({e}): {s!r}") from e
            if not np.all(np.isfinite(vals)):
                raise TrajectoryFormatError(f"{path}:{lineno}: non-finite value: {s!r}")
            qn = np.linalg.norm(vals[4:])
            if qn < 1e-6:
                raise TrajectoryFormatError(f"{path}:{lineno}: zero quaternion: {s!r}")
            rows.append(vals)
            linenos.append(lineno)
    if not rows:
        raise TrajectoryFormatError(f"{path}: no poses in file")
    data = np.asarray(rows, np.float64)
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    dup = np.nonzero(np.diff(data[:, 0]) == 0)[0]
    if dup.size:
        a, b = sorted((linenos[order[dup[0]]], linenos[order[dup[0] + 1]]))
        raise TrajectoryFormatError(
            f"{path}:{b}: duplicate timestamp {float(data[dup[0], 0])!r} (also on line {a})"
        )
    quats = data[:, 4:8] / np.linalg.norm(data[:, 4:8], axis=1, keepdims=True)
    return TumTrajectory(data[:, 0].copy(), data[:, 1:4].copy(), quats)


def write_tum(path: str | os.PathLike, traj: TumTrajectory, header: str | None = None) -> None:
    """Write a TUM file (``world_from_cam``), creating parent folders."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        if header:
            for line in header.splitlines():
                f.write(f"# {line}\n")
        for t, p, q in zip(traj.timestamps, traj.positions, traj.quats_xyzw, strict=True):
            f.write(
                f"{t:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )
