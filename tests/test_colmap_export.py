"""COLMAP export: pycolmap (an independent reader) loads it with the right cameras,
images, rig and points, and the poses it reads equal the ones written."""

import numpy as np
import pytest

from jaxrig.io.colmap import export_colmap

pycolmap = pytest.importorskip("pycolmap")


def _rot(axis, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _se3(R, t):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def _case(k=3, f=4, p=200, seed=0):
    rng = np.random.default_rng(seed)
    rel = np.stack([_se3(_rot(1, 50 * (i - 1)), [0.1 * (i - 1), 0, 0]) for i in range(k)])
    rel[1] = np.eye(4)
    cfw = np.stack([_se3(_rot(1, 3 * t), [0, 0, -0.5 * t]) for t in range(f)])
    pts = rng.uniform([-5, -2, 2], [5, 2, 10], (p, 3))
    intr = np.array([[60.0 + i, 60.0 + i, 32.0, 24.0] for i in range(k)])
    return rel, cfw, pts, intr


@pytest.mark.parametrize("binary", [False, True])
def test_pycolmap_loads_export(tmp_path, binary):
    rel, cfw, pts, intr = _case()
    names = ["cam0", "cam1", "cam2"]
    frames = [0, 2, 5, 7]
    out = tmp_path / "colmap"
    info = export_colmap(out, names, intr, (64, 48), 1, rel, frames, cfw, pts,
                         np.full((len(pts), 3), 0.25), binary=binary)
    assert info["images"] == 12 and info["cameras"] == 3 and info["points"] == 200
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_cameras() == 3
    assert rec.num_images() == 12
    assert rec.num_reg_images() == 12
    assert rec.num_points3D() == 200
    assert rec.num_rigs() == 1 and rec.num_frames() == 4
    for cid, cam in rec.cameras.items():
        np.testing.assert_allclose(cam.params, intr[cid - 1])
        assert (cam.width, cam.height) == (64, 48)
    for image in rec.images.values():
        cam_idx = image.camera_id - 1
        fi = frames.index(int(image.name.split("/")[1][:6]))
        assert image.name.startswith(names[cam_idx] + "/")
        want = rel[cam_idx] @ cfw[fi]
        got = image.cam_from_world().matrix()
        np.testing.assert_allclose(got, want[:3], atol=1e-6)
    # every observation reprojects exactly where it was written
    errs = []
    for _pid, p3 in rec.points3D.items():
        for el in p3.track.elements:
            image = rec.images[el.image_id]
            cam = rec.cameras[image.camera_id]
            xy = cam.img_from_cam(image.cam_from_world() * p3.xyz)
            errs.append(np.linalg.norm(xy - image.points2D[el.point2D_idx].xy))
    assert len(errs) > 0 and max(errs) < 1e-3


def test_export_replaces_atomically(tmp_path):
    rel, cfw, pts, intr = _case(f=2, p=10)
    out = tmp_path / "colmap"
    export_colmap(out, ["a", "b", "c"], intr, (64, 48), 1, rel, [0, 1], cfw, pts)
    export_colmap(out, ["a", "b", "c"], intr, (64, 48), 1, rel, [0], cfw[:1], None)
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_images() == 3 and rec.num_points3D() == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".colmap-")]
