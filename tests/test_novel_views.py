"""Off-trajectory / wide-FOV GT views: consistent with the generator's geometry.

Oracles: the multi-view check of tests/test_synthetic.py (unproject a view's pixels at
their GT depth, project into a rig camera of the same frame, compare depth and colour
there), the closed-form pose arithmetic of the displacement, and a zero displacement
reproducing the rig's own central image and depth.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from test_synthetic import check_consistent

from jaxrig.io import synthetic as syn
from jaxrig.io.synthetic import novel_views as nv
from jaxrig.io.tum import read_tum

W, H = 64, 48
VIEWS = (nv.NovelView("yaw+30", yaw_deg=30.0), nv.NovelView("lat-1.0", lateral_m=-1.0),
         nv.NovelView("wide", focal_scale=0.6), nv.NovelView("same"))
FRAMES = (0, 2)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A 3-frame street/front3 scene with novel views at frames 0 and 2."""
    out = str(tmp_path_factory.mktemp("novel"))
    scene = syn.build_scene("street", 0)
    rig = syn.make_rig("front3", 0, W, H)
    traj = syn.trajectory(scene, 3, 4.0, 0)
    syn.write_scene(out, scene, rig, traj, syn.CaptureOptions(), meta={"seed": 0})
    summary = nv.write_novel_views(out, scene, rig, traj, FRAMES, VIEWS)
    return out, rig, summary


def _rig_image(out, cam, f):
    return cv2.imread(os.path.join(out, cam, f"{f:06d}.png"))[..., ::-1].astype(np.float64) / 255


@pytest.mark.parametrize("view, cam, min_overlap", [
    ("yaw+30", "cam1", 0.1), ("yaw+30", "cam2", 0.1), ("lat-1.0", "cam1", 0.1),
    ("lat-1.0", "cam0", 0.05), ("wide", "cam1", 0.1), ("wide", "cam0", 0.05)])
def test_novel_views_consistent_with_rig_cameras(written, view, cam, min_overlap):
    out, rig, _ = written
    views = nv.read_novel_views(out)
    intr = json.load(open(os.path.join(out, "gt", "intrinsics.json")))[cam]
    k_j = np.array([intr[k] for k in ("fx", "fy", "cx", "cy")])
    world_from_j = read_tum(os.path.join(out, "gt", f"{cam}.txt")).matrices()
    for i, f in enumerate(views.frames):
        img_i = views.image(view, f).astype(np.float64) / 255
        d_j = np.load(os.path.join(out, "gt", "depth", cam, f"{f:06d}.npy"))
        check_consistent(img_i, views.depth(view, f), views.intrinsics[view],
                         views.world_from_view[view][i], _rig_image(out, cam, f), d_j, k_j,
                         world_from_j[f], min_overlap, label=f"{view} -> {cam}, frame {f}")


def test_zero_displacement_reproduces_the_central_camera(written):
    out, rig, _ = written
    views = nv.read_novel_views(out)
    assert views.central == "cam1" and (views.width, views.height) == (W, H)
    for i, f in enumerate(FRAMES):
        same = views.image("same", f).astype(int)
        assert np.abs(same - (_rig_image(out, "cam1", f) * 255).round().astype(int)).max() <= 1
        d_rig = np.load(os.path.join(out, "gt", "depth", "cam1", f"{f:06d}.npy"))
        np.testing.assert_allclose(views.depth("same", f), d_rig, rtol=1e-5)
        np.testing.assert_allclose(views.world_from_view["same"][i],
                                   read_tum(os.path.join(out, "gt", "cam1.txt")).matrices()[f],
                                   atol=1e-8)


def test_pose_and_intrinsics_arithmetic(written):
    out, rig, summary = written
    assert summary["images"] == len(FRAMES) * len(VIEWS)
    views = nv.read_novel_views(out)
    central = read_tum(os.path.join(out, "gt", "cam1.txt")).matrices()[list(FRAMES)]
    for v in VIEWS:
        w_v = views.world_from_view[v.name]
        # Optical axes differ by the yaw, about the central camera's y axis.
        cos = np.einsum("fi,fi->f", w_v[:, :3, 2], central[:, :3, 2])
        np.testing.assert_allclose(np.degrees(np.arccos(np.clip(cos, -1, 1))), abs(v.yaw_deg),
                                   atol=1e-5)
        np.testing.assert_allclose(np.einsum("fi,fi->f", w_v[:, :3, 1], central[:, :3, 1]), 1.0,
                                   atol=1e-9)
        # The centre moves by lateral_m along the central camera's x axis (right).
        shift = np.einsum("fi,fi->f", w_v[:, :3, 3] - central[:, :3, 3], central[:, :3, 0])
        np.testing.assert_allclose(shift, v.lateral_m, atol=1e-6)
        np.testing.assert_allclose(views.intrinsics[v.name][:2],
                                   rig.intrinsics[1][:2] * v.focal_scale, rtol=1e-12)
        np.testing.assert_allclose(views.intrinsics[v.name][2:], (W / 2, H / 2))
    # Yaw > 0 turns the view right: its optical axis leans towards the central camera's +x.
    w_yaw = views.world_from_view["yaw+30"]
    assert np.all(np.einsum("fi,fi->f", w_yaw[:, :3, 2], central[:, :3, 0]) > 0.45)


def test_ensure_from_the_scene_folder_matches_and_caches(written, tmp_path):
    out, _, _ = written
    # A copy of the scene without gt/novel: rendered from the folder's own GT files.
    import shutil

    copy = str(tmp_path / "scene")
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("novel"))
    got, generated = nv.ensure_novel_views(copy, [2], VIEWS[:2])
    assert generated and got.frames == (2,)
    ref = nv.read_novel_views(out)
    for v in VIEWS[:2]:
        diff = np.abs(got.image(v.name, 2).astype(int) - ref.image(v.name, 2).astype(int))
        assert np.mean(diff > 1) < 0.01
    again, generated = nv.ensure_novel_views(copy, [2], VIEWS[:2])
    assert not generated and again.frames == (2,)


def test_bad_arguments(written, tmp_path):
    out, rig, _ = written
    scene = syn.build_scene("street", 0)
    traj = syn.trajectory(scene, 3, 4.0, 0)
    with pytest.raises(ValueError, match="outside"):
        nv.write_novel_views(str(tmp_path), scene, rig, traj, [5], VIEWS[:1])
    with pytest.raises(ValueError, match="duplicate"):
        nv.write_novel_views(str(tmp_path), scene, rig, traj, [0], VIEWS[:1] * 2)
    with pytest.raises(ValueError, match="name"):
        nv.write_novel_views(str(tmp_path), scene, rig, traj, [0], [nv.NovelView("a/b")])
    with pytest.raises(ValueError, match="focal_scale"):
        nv.write_novel_views(str(tmp_path), scene, rig, traj, [0], [nv.NovelView("x", 0, 0, 0)])
    with pytest.raises(FileNotFoundError, match="views.json"):
        nv.read_novel_views(str(tmp_path / "nothing"))
