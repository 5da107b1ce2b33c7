"""Export a reconstruction as a COLMAP sparse model (text, optionally binary).

Files (COLMAP ≥ 3.12 layout, which pycolmap 4 reads; older readers ignore the rig
files):

* ``cameras.txt``: one ``PINHOLE`` camera per rig camera (``fx fy cx cy``; COLMAP's
  pixel convention — centre of the top-left pixel at (0.5, 0.5) — is jaxrig's).
* ``rigs.txt``: one rig, the central camera as reference sensor, every other camera
  with its ``sensor_from_rig = cam_from_central``.
* ``frames.txt``: one frame per exported timestep, ``rig_from_world =
  central_from_world``, holding that timestep's K images.
* ``images.txt``: one image per (timestep, camera), ``cam_from_world`` as COLMAP's
  ``QW QX QY QZ TX TY TZ`` (world-to-camera), name ``{camera}/{frame:06d}.png`` (the
  rig layout's file names), and its 2D observations of the exported points.
* ``points3D.txt``: points with colour; each point's track lists the images in whose
  frustum it projects (in front, inside the image), its 2D point at the projection.

All poses in the reconstruction's world frame. `export_colmap` writes into a temp
folder and renames it into place.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Sequence

import numpy as np

__all__ = ["export_colmap"]


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    from jaxrig.io.tum import matrix_to_quat_xyzw

    q = matrix_to_quat_xyzw(np.asarray(R, np.float64)[None])[0]
    q = np.array([q[3], q[0], q[1], q[2]])
    return q if q[0] >= 0 else -q


def _pose_str(M: np.ndarray) -> str:
    q = _quat_wxyz(M[:3, :3])
    t = M[:3, 3]
    return " ".join(f"{v:.10g}" for v in (*q, *t))


def export_colmap(
    out_dir: str | os.PathLike,
    names: Sequence[str],
    intrinsics: np.ndarray,
    image_size: tuple[int, int],
    central: int,
    cam_from_central: np.ndarray,
    frames: Sequence[int],
    central_from_world: np.ndarray,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    binary: bool = False,
) -> dict:
    """Write a COLMAP sparse model.

    Args:
      out_dir: destination folder (replaced if it exists).
      names: K camera names (image names are ``{name}/{frame:06d}.png``).
      intrinsics: ``[K, 4]`` ``(fx, fy, cx, cy)`` pixels.
      image_size: ``(width, height)``.
      central: central camera index.
      cam_from_central: ``[K, 4, 4]`` (identity for the central camera).
      frames: ``[F]`` source frame indices of the exported timesteps.
      central_from_world: ``[F, 4, 4]`` central poses of those timesteps.
      points: ``[P, 3]`` world points (e.g. Gaussian means) or None.
      colors: ``[P, 3]`` RGB in [0, 1].
      binary: also write ``cameras.bin``, ``images.bin``, ``points3D.bin`` (and the rig
        files) through pycolmap.

    Returns:
      ``{"cameras": K, "images": F·K, "points": P, "observations": ...}``.
    """
    k = len(names)
    w, h = map(int, image_size)
    intr = np.asarray(intrinsics, np.float64)
    rel = np.asarray(cam_from_central, np.float64)
    cfw_c = np.asarray(central_from_world, np.float64)
    frames = [int(f) for f in frames]
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64)
    cols = (np.full((pts.shape[0], 3), 0.5) if colors is None
            else np.clip(np.asarray(colors, np.float64), 0, 1))
    out_dir = os.path.abspath(os.fspath(out_dir))
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".colmap-", dir=parent)

    # observations: every point in every image it projects into
    obs = {}  # image_id -> list of (x, y, point_id)
    tracks = [[] for _ in range(pts.shape[0])]
    image_rows = []
    for fi, f in enumerate(frames):
        for ci in range(k):
            image_id = fi * k + ci + 1
            cfw = rel[ci] @ cfw_c[fi]
            image_rows.append((image_id, cfw, ci + 1, f"{names[ci]}/{f:06d}.png"))
            lst = []
            if pts.shape[0]:
                pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
                z = pc[:, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    u = intr[ci, 0] * pc[:, 0] / z + intr[ci, 2]
                    v = intr[ci, 1] * pc[:, 1] / z + intr[ci, 3]
                ok = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
                for pid in np.flatnonzero(ok):
                    tracks[pid].append((image_id, len(lst)))
                    lst.append((u[pid], v[pid], pid + 1))
            obs[image_id] = lst
    try:
        with open(os.path.join(tmp, "cameras.txt"), "w") as fh:
            fh.write("# Camera list with one line of data per camera:\n"
                     "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                     f"# Number of cameras: {k}\n")
            for ci in range(k):
                fx, fy, cx, cy = intr[ci]
                fh.write(f"{ci + 1} PINHOLE {w} {h} {fx:.10g} {fy:.10g} {cx:.10g} {cy:.10g}\n")
        with open(os.path.join(tmp, "rigs.txt"), "w") as fh:
            fh.write("# Rig calib list with one line of data per calib:\n"
                     "#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as "
                     "(SENSOR_TYPE, SENSOR_ID, HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])\n"
                     "# Number of rigs: 1\n")
            sensors = [f"CAMERA {ci + 1} 1 {_pose_str(rel[ci])}" for ci in range(k)
                       if ci != central]
            fh.write(" ".join([f"1 {k} CAMERA {central + 1}", *sensors]) + "\n")
        with open(os.path.join(tmp, "frames.txt"), "w") as fh:
            fh.write("# Frame list with one line of data per frame:\n"
                     "#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], "
                     "NUM_DATA_IDS, DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)\n"
                     f"# Number of frames: {len(frames)}\n")
            for fi in range(len(frames)):
                data = " ".join(f"CAMERA {ci + 1} {fi * k + ci + 1}" for ci in range(k))
                fh.write(f"{fi + 1} 1 {_pose_str(cfw_c[fi])} {k} {data}\n")
        n_obs = sum(len(v) for v in obs.values())
        with open(os.path.join(tmp, "images.txt"), "w") as fh:
            fh.write("# Image list with two lines of data per image:\n"
                     "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                     "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                     f"# Number of images: {len(image_rows)}\n")
            for image_id, cfw, cam_id, name in image_rows:
                fh.write(f"{image_id} {_pose_str(cfw)} {cam_id} {name}\n")
                fh.write(" ".join(f"{x:.6f} {y:.6f} {p}" for x, y, p in obs[image_id]) + "\n")
        with open(os.path.join(tmp, "points3D.txt"), "w") as fh:
            fh.write("# 3D point list with one line of data per point:\n"
                     "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as "
                     "(IMAGE_ID, POINT2D_IDX)\n"
                     f"# Number of points: {pts.shape[0]}\n")
            rgb = np.round(cols * 255).astype(int)
            for pid in range(pts.shape[0]):
                tr = " ".join(f"{i} {j}" for i, j in tracks[pid])
                x, y, z = pts[pid]
                r, g, b = rgb[pid]
                fh.write(f"{pid + 1} {x:.8g} {y:.8g} {z:.8g} {r} {g} {b} 0 {tr}\n")
        if binary:
            import pycolmap

            pycolmap.Reconstruction(tmp).write_binary(tmp)
        if os.path.isdir(out_dir):
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"cameras": k, "images": len(image_rows), "points": int(pts.shape[0]),
            "observations": int(n_obs)}
