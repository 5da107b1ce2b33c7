"""Synthetic scenes: ground truth checked against geometry, not against earlier output.

Oracles: multi-view consistency of the written GT (unproject in one camera, project
into another), closed-form depths of planes, the mean of a texture far beyond the
pixel footprint, the exact coverage fraction of an edge under 3x3 supersampling.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import jaxlie
import numpy as np
import pytest

from jaxrig.io import synthetic as syn
from jaxrig.io.tum import read_tum

W, H = 64, 48
GAINS = (1.0, 0.8, 1.1)


@pytest.fixture(scope="module")
def street():
    return syn.build_scene("street", 0)


@pytest.fixture(scope="module")
def aerial():
    return syn.build_scene("aerial", 3)


@pytest.fixture(scope="module")
def written(street, tmp_path_factory):
    """A 3-frame street/front3 capture with exposure gains, written to disk."""
    out = str(tmp_path_factory.mktemp("street"))
    rig = syn.make_rig("front3", 0, W, H)
    traj = syn.trajectory(street, 3, 4.0, 0)
    syn.write_scene(out, street, rig, traj, syn.CaptureOptions(exposure_gains=GAINS))
    return out, rig, traj


def _image(out, cam, i):
    return cv2.imread(os.path.join(out, cam, f"{i:06d}.png"))[..., ::-1].astype(np.float64) / 255


def _depth(out, cam, i):
    return np.load(os.path.join(out, "gt", "depth", cam, f"{i:06d}.npy"))


def _bilinear(img, u, v):
    """Sample ``img [H, W, ...]`` at continuous pixel coordinates (centres at +0.5)."""
    h, w = img.shape[:2]
    x, y = np.clip(u - 0.5, 0, w - 1.001), np.clip(v - 0.5, 0, h - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _planar(depth, tol=0.01):
    """Pixels whose 3x3 neighbourhood lies on one plane.

    Inverse z-depth is exactly affine in pixel coordinates over a plane, so its
    second differences vanish there and jump at occlusion edges and creases.
    """
    finite = np.isfinite(depth)
    inv = np.where(finite, 1.0 / np.where(finite, depth, 1.0), 0.0)
    ok = cv2.erode(finite.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    pad = np.pad(inv, 1, mode="edge")
    c = pad[1:-1, 1:-1]
    for a, b in (((0, 1), (2, 1)), ((1, 0), (1, 2)), ((0, 0), (2, 2)), ((0, 2), (2, 0))):
        lap = pad[a[0] : a[0] + c.shape[0], a[1] : a[1] + c.shape[1]] + pad[
            b[0] : b[0] + c.shape[0], b[1] : b[1] + c.shape[1]] - 2 * c
        ok &= np.abs(lap) <= tol * c
    return ok


# ---------------------------------------------------------------- GT consistency


def _check_pair(out, rig, gains, cam_i, cam_j, frames, min_overlap=0.1):
    """GT of camera i, unprojected and projected into camera j, agrees with j's GT."""
    intr = json.load(open(os.path.join(out, "gt", "intrinsics.json")))
    names = rig.camera_names
    ki = np.array([intr[names[cam_i]][k] for k in ("fx", "fy", "cx", "cy")])
    kj = np.array([intr[names[cam_j]][k] for k in ("fx", "fy", "cx", "cy")])
    world_from_i = read_tum(os.path.join(out, "gt", f"{names[cam_i]}.txt")).matrices()
    world_from_j = read_tum(os.path.join(out, "gt", f"{names[cam_j]}.txt")).matrices()
    for f in range(frames):
        d_i, d_j = _depth(out, names[cam_i], f), _depth(out, names[cam_j], f)
        img_i = _image(out, names[cam_i], f) / gains[cam_i]
        img_j = _image(out, names[cam_j], f) / gains[cam_j]
        check_consistent(img_i, d_i, ki, world_from_i[f], img_j, d_j, kj, world_from_j[f],
                         min_overlap, label=f"frame {f}")


def check_consistent(img_i, d_i, k_i, world_from_i, img_j, d_j, k_j, world_from_j,
                     min_overlap, label=""):
    """View i's GT (image ``[H, W, 3]``, z-depth ``[H, W]``, intrinsics fx, fy, cx, cy,
    world_from_cam ``[4, 4]``), unprojected and projected into view j, agrees with j's GT.
    Also used by tests/test_novel_views.py."""
    h, w = d_i.shape
    vv, uu = np.mgrid[0:h, 0:w] + 0.5
    # Unproject camera i's pixel centres at their GT z-depth (plain NumPy pinhole).
    p_i = np.stack([(uu - k_i[2]) / k_i[0] * d_i, (vv - k_i[3]) / k_i[1] * d_i, d_i], -1)
    ok = _planar(d_i)
    p_i = np.where(ok[..., None], p_i, 1.0)
    j_from_i = np.linalg.inv(world_from_j) @ world_from_i
    p_j = p_i @ j_from_i[:3, :3].T + j_from_i[:3, 3]
    z = p_j[..., 2]
    u_j = k_j[0] * p_j[..., 0] / np.maximum(z, 1e-6) + k_j[2]
    v_j = k_j[1] * p_j[..., 1] / np.maximum(z, 1e-6) + k_j[3]
    inside = ok & (z > 0.5) & (u_j > 1) & (u_j < w - 1) & (v_j > 1) & (v_j < h - 1)
    col = np.clip(np.floor(u_j).astype(int), 0, w - 1)
    row = np.clip(np.floor(v_j).astype(int), 0, h - 1)
    cand = inside & _planar(d_j)[row, col]
    # Bilinear in inverse depth: exact on a plane.
    d_look = 1.0 / _bilinear(np.where(np.isfinite(d_j), 1.0 / d_j, 1e-9), u_j, v_j)
    occluded = z > d_look * 1.02  # something nearer in camera j
    seen_through = z < d_look * 0.98  # camera j sees past a surface camera i saw
    vis = cand & ~occluded
    assert vis.sum() > min_overlap * w * h, f"{label}: too little overlap ({vis.sum()} px)"
    assert seen_through[cand].mean() < 0.02
    rel = np.abs(z - d_look)[vis] / d_look[vis]
    assert np.median(rel) < 1e-4 and np.percentile(rel, 95) < 5e-3
    c_j = _bilinear(img_j, u_j, v_j)
    unsat = (img_i.max(-1) < 0.85) & (c_j.max(-1) < 0.85)
    diff = np.abs(img_i - c_j).mean(-1)[vis & unsat]
    assert np.median(diff) < 0.02, f"{label}: colour median diff {np.median(diff):.3f}"
    assert np.percentile(diff, 90) < 0.06


@pytest.mark.parametrize("cam_i, cam_j", [(1, 0), (1, 2), (0, 1)])
def test_gt_depth_and_colour_agree_across_cameras(written, cam_i, cam_j):
    out, rig, _ = written
    _check_pair(out, rig, GAINS, cam_i, cam_j, 3)


@pytest.mark.parametrize("scene, rig_name, pairs", [("aerial", "drone2", [(0, 1), (1, 0)]),
                                                    ("street", "helmet5", [(0, 1), (0, 4)])])
def test_gt_consistency_other_scenes_and_rigs(tmp_path, request, scene, rig_name, pairs):
    world = request.getfixturevalue("aerial") if scene == "aerial" else syn.build_scene(scene, 3)
    rig = syn.make_rig(rig_name, 3, 96, 72)
    gains = tuple(np.linspace(0.85, 1.1, len(rig)).tolist())
    syn.write_scene(str(tmp_path), world, rig, syn.trajectory(world, 2, 4.0, 3),
                    syn.CaptureOptions(exposure_gains=gains))
    for cam_i, cam_j in pairs:
        _check_pair(str(tmp_path), rig, gains, cam_i, cam_j, 2, min_overlap=0.05)


# ---------------------------------------------------------------- layout on disk


def test_files_layout_counts_and_formats(written):
    out, rig, traj = written
    meta = json.load(open(os.path.join(out, "rig.json")))
    assert meta["cameras"] == ["cam0", "cam1", "cam2"] and meta["fps"] == 4.0
    assert len(meta["timestamps"]) == 3
    intr = json.load(open(os.path.join(out, "gt", "intrinsics.json")))
    gt_rig = json.load(open(os.path.join(out, "gt", "rig.json")))
    assert gt_rig["central_camera"] == "cam1"
    np.testing.assert_allclose(gt_rig["cameras"]["cam1"]["central_from_cam"], np.eye(4), atol=1e-12)
    for c, name in enumerate(rig.camera_names):
        pngs = sorted(os.listdir(os.path.join(out, name)))
        assert pngs == [f"{i:06d}.png" for i in range(3)]
        img = cv2.imread(os.path.join(out, name, pngs[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        depths = sorted(os.listdir(os.path.join(out, "gt", "depth", name)))
        assert depths == [f"{i:06d}.npy" for i in range(3)]
        d = np.load(os.path.join(out, "gt", "depth", name, depths[0]))
        assert d.shape == (H, W) and d.dtype == np.float32
        tum = read_tum(os.path.join(out, "gt", f"{name}.txt"))
        assert len(tum) == 3
        np.testing.assert_allclose(tum.timestamps, meta["timestamps"])
        fx, fy, cx, cy = rig.intrinsics[c]
        assert intr[name] == pytest.approx(
            {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": W, "height": H})
        assert (cx, cy) == (W / 2, H / 2)
        assert gt_rig["cameras"][name]["exposure_gain"] == GAINS[c]


def test_extra_pose_render_equals_written_image(written, street):
    out, rig, _ = written
    tum = read_tum(os.path.join(out, "gt", "cam2.txt"))
    world_from_cam = tum.matrices()[1]
    rgb, depth = syn.render_view(street, np.linalg.inv(world_from_cam), rig.intrinsics[2], W, H)
    expect = np.clip(np.rint(np.clip(rgb * GAINS[2], 0, 1) * 255), 0, 255)
    got = _image(out, "cam2", 1) * 255
    assert np.abs(expect - got).max() <= 1.0
    np.testing.assert_allclose(depth, _depth(out, "cam2", 1), rtol=1e-4)
    # The same pose as a float32 jaxlie.SE3 renders the same image (up to edge pixels
    # that a float32 rounding of the pose moves across a sub-sample).
    pose = jaxlie.SE3.from_matrix(np.linalg.inv(world_from_cam).astype(np.float32))
    rgb_se3, _ = syn.render_view(street, pose, rig.intrinsics[2], W, H)
    assert np.mean(np.abs(rgb_se3 - rgb) > 2 / 255) < 0.01


def test_tile_culling_changes_nothing(written, street):
    # Reference: every tile casts against every primitive.
    _, rig, traj = written
    poses = syn.camera_poses(traj, rig, [0.25, 0.5])
    for world_from_cam in poses.reshape(-1, 4, 4):
        cam_from_world = np.linalg.inv(world_from_cam)
        rgb, depth = syn.render_view(street, cam_from_world, rig.intrinsics[0], W, H)
        rgb_all, depth_all = syn.render_view(street, cam_from_world, rig.intrinsics[0], W, H,
                                             cull=False)
        np.testing.assert_array_equal(rgb, rgb_all)
        np.testing.assert_array_equal(depth, depth_all)


# ---------------------------------------------------------------- analytic ray casting


def _flat_scene(boxes=(), sun=(-1.0, 0.0, 0.0), ground_value=0.5, texture=None, period=1.0):
    b = syn.SceneBuilder()
    grey = b.material(np.full((4, 4, 3), ground_value, np.float32), wrap=True)
    mat = grey if texture is None else b.material(texture, wrap=True)
    face = (mat, (1.0 / period, 1.0 / period), (0.0, 0.0))
    for centre, half in boxes:
        b.box(centre, half, [face] * 3)
    sky = syn.Sky(np.full(3, 0.9, np.float32), np.full(3, 0.6, np.float32),
                  np.asarray(sun, np.float32) / np.linalg.norm(sun))
    return b.build("flat", 0, (grey, (1.0, 1.0), (0.0, 0.0)), sky, {})


def _looking_along_x(position, roll=0.0):
    """``cam_from_world [4, 4]`` of a camera at ``position`` looking along world +x."""
    c, s = np.cos(roll), np.sin(roll)
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # world_from_cam
    r = level @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3], world_from_cam[:3, 3] = r, position
    return np.linalg.inv(world_from_cam)


def test_plane_at_known_distance_has_constant_z_depth():
    # A wall whose face is the plane x = 10, seen from x = 0 along +x (rolled by 30 deg).
    scene = _flat_scene(boxes=[((60.0, 0.0, 20.0), (50.0, 50.0, 50.0))])
    _, depth = syn.render_view(scene, _looking_along_x((0.0, 0.0, 20.0), np.deg2rad(30)),
                               (50.0, 50.0, W / 2, H / 2), W, H)
    np.testing.assert_allclose(depth, 10.0, rtol=2e-5)


def test_ground_plane_depth_closed_form_and_sky():
    scene = _flat_scene()
    fy, cy, h = 40.0, H / 2, 2.0
    _, depth = syn.render_view(scene, _looking_along_x((0.0, 0.0, h)), (40.0, fy, W / 2, cy), W, H)
    v = np.arange(H) + 0.5
    expect = np.where(v > cy, h * fy / np.maximum(v - cy, 1e-9), np.inf)
    np.testing.assert_allclose(depth, np.repeat(expect[:, None], W, 1), rtol=1e-4)


def test_texture_far_beyond_footprint_renders_its_mean():
    # 1 cm black/white stripes seen from 60 m (pixel ~ 1 m): must average to grey,
    # not alias into black and white stripes.
    stripes = np.zeros((64, 64, 3), np.float32)
    stripes[:, ::2] = 1.0
    scene = _flat_scene(boxes=[((110.0, 0.0, 5.0), (50.0, 50.0, 50.0))], texture=stripes,
                        period=0.64)
    rgb, _ = syn.render_view(scene, _looking_along_x((0.0, 0.0, 5.0)), (50.0, 50.0, W / 2, H / 2),
                             W, H)
    face = rgb[: H // 2 - 4]  # rows above the horizon see only the wall
    assert abs(face.mean() - 0.5) < 0.02 and face.std() < 0.02


def test_edge_coverage_is_box_filtered_over_3x3_samples():
    # A white wall edge at 0.4 of a pixel column in front of a black far wall: the
    # sub-samples at 1/6, 1/2, 5/6 of the column give exactly 1/3 white.
    f, dist = 50.0, 10.0
    edge_u = 40.4  # continuous image x of the wall edge
    y_edge = -(edge_u - W / 2) / f * dist  # camera x = world -y
    near = ((dist + 1.0, y_edge + 20.0, 5.0), (1.0, 20.0, 50.0))
    black = np.zeros((4, 4, 3), np.float32)
    b = syn.SceneBuilder()
    white = b.material(np.ones((4, 4, 3), np.float32), wrap=True)
    dark = b.material(black, wrap=True)
    b.box(*near, [(white, (1.0, 1.0), (0.0, 0.0))] * 3)
    b.box((80.0, 0.0, 5.0), (20.0, 80.0, 50.0), [(dark, (1.0, 1.0), (0.0, 0.0))] * 3)
    sky = syn.Sky(np.zeros(3, np.float32), np.zeros(3, np.float32),
                  np.array([-1.0, 0.0, 0.0], np.float32))
    scene = b.build("edge", 0, (dark, (1.0, 1.0), (0.0, 0.0)), sky, {})
    rgb, _ = syn.render_view(scene, _looking_along_x((0.0, 0.0, 5.0)), (f, f, W / 2, H / 2), W, H)
    rows = slice(4, H // 2 - 4)
    np.testing.assert_allclose(rgb[rows, 40], 1.0 / 3.0, atol=2e-3)
    np.testing.assert_allclose(rgb[rows, 38], 1.0, atol=2e-3)  # left of the edge: white wall
    np.testing.assert_allclose(rgb[rows, 42], 0.0, atol=2e-3)  # right: the far dark wall


# ---------------------------------------------------------------- determinism and rigs


def test_scene_deterministic_under_seed_and_seeds_differ(street):
    again = syn.build_scene("street", 0)
    np.testing.assert_array_equal(again.atlas.texels, street.atlas.texels)
    np.testing.assert_array_equal(again.boxes.centre, street.boxes.centre)
    other = syn.build_scene("street", 1)
    assert other.boxes.centre.shape != street.boxes.centre.shape or not np.allclose(
        other.boxes.centre, street.boxes.centre)
    t0, t1 = syn.trajectory(street, 10, 4.0, 0), syn.trajectory(street, 10, 4.0, 1)
    p0 = syn.world_from_body(t0, t0.frame_times())
    np.testing.assert_array_equal(p0, syn.world_from_body(syn.trajectory(street, 10, 4.0, 0),
                                                          t0.frame_times()))
    assert not np.allclose(p0, syn.world_from_body(t1, t1.frame_times()))


@pytest.mark.parametrize("name, yaws", [("front3", (-50, 0, 50)),
                                        ("helmet5", (0, 72, 144, -144, -72)),
                                        ("drone2", None)])
def test_rig_presets(name, yaws):
    rig = syn.make_rig(name, 3, 320, 240)
    assert len(rig) == len(rig.camera_names)
    f = rig.intrinsics[:, 0]
    rel = np.abs(f[:, None] / f[None, :] - 1) + np.eye(len(f))
    assert rel.min() > 0.02, f"focal lengths too similar: {f}"
    assert np.all(np.abs(f / f.mean() - 1) < 0.12)
    np.testing.assert_array_equal(rig.intrinsics[:, 2:], [[160.0, 120.0]] * len(rig))
    centres = rig.body_from_cam[:, :3, 3]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)[np.triu_indices(len(rig), 1)]
    assert dist.min() >= 0.05 and dist.max() <= 0.20
    np.testing.assert_allclose(rig.central_from_cam()[rig.central], np.eye(4), atol=1e-12)
    fwd = rig.body_from_cam[:, :3, 2]  # optical axes in the body frame
    if yaws is not None:
        got = np.rad2deg(np.arctan2(fwd[:, 0], fwd[:, 2]))
        np.testing.assert_allclose(got, yaws, atol=3.0)
    else:  # both pitched down (+y is down in the body frame), overlapping
        assert np.all(fwd[:, 1] > 0.7)
        assert np.rad2deg(np.arccos(fwd[0] @ fwd[1])) < 50
    np.testing.assert_array_equal(syn.make_rig(name, 3, 320, 240).intrinsics, rig.intrinsics)


def _heading_deg(poses):
    fwd = poses[:, :3, 2]  # body z (forward) in the world
    return np.rad2deg(np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0])))


def test_trajectories_smooth_realistic_and_turning(street, aerial):
    traj = syn.trajectory(street, 60, 4.0, 0)
    body = syn.world_from_body(traj, traj.frame_times())
    pos = body[:, :3, 3]
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert np.all((step > 1.0) & (step < 1.5))  # metres per frame at 4 fps
    assert np.ptp(pos[:, 0]) > 70  # a good part of the ~100 m street
    assert np.all(np.abs(pos[:, 1]) < 1.2) and np.all(np.abs(pos[:, 2] - 1.6) < 0.1)
    heading = _heading_deg(body)
    assert np.ptp(heading) > 4  # rotation is exercised ...
    assert np.abs(np.diff(heading, 2)).max() < 1.5  # ... smoothly (deg per frame^2)
    np.testing.assert_allclose(body[:, :3, :3] @ body[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (60, 3, 3)), atol=1e-12)
    traj = syn.trajectory(aerial, 60, 4.0, 3)
    body = syn.world_from_body(traj, traj.frame_times())
    assert np.all((body[:, 2, 3] > 40) & (body[:, 2, 3] < 80))
    step = np.linalg.norm(np.diff(body[:, :3, 3], axis=0), axis=1)
    assert np.all((step > 1.5) & (step < 4.0))
    assert np.ptp(_heading_deg(body)) > 3
    assert np.abs(body[:, :2, 3]).max() < aerial.layout["half_extent"]  # stays over the city


# ---------------------------------------------------------------- capture options


def test_time_offset_motion_blur_and_noise(street):
    rig = syn.make_rig("front3", 0, W, H)
    traj = syn.trajectory(street, 4, 4.0, 0)
    plain = syn.CaptureOptions()
    img0, d0, pose0 = syn.capture_frame(street, rig, traj, 2, 0, plain)
    late = syn.CaptureOptions(time_offsets=(0.1, 0.0, 0.0))
    img1, _, pose1 = syn.capture_frame(street, rig, traj, 2, 0, late)
    np.testing.assert_allclose(pose1, syn.camera_poses(traj, rig, [0.6])[0, 0], atol=1e-12)
    assert np.linalg.norm(pose1[:3, 3] - pose0[:3, 3]) > 0.3 and np.any(img1 != img0)
    blur = syn.CaptureOptions(motion_blur_samples=3, exposure_time=0.2)
    img2, d2, pose2 = syn.capture_frame(street, rig, traj, 2, 0, blur)
    np.testing.assert_array_equal(d2, d0)  # depth and pose of the mid-exposure instant
    np.testing.assert_array_equal(pose2, pose0)
    diff = np.abs(img2.astype(float) - img0) / 255
    assert 0 < diff.mean() < 0.1
    noisy = syn.CaptureOptions(noise_sigma=0.03, seed=5)
    img3, _, _ = syn.capture_frame(street, rig, traj, 2, 0, noisy)
    resid = (img3.astype(float) - img0) / 255
    mid = (img0 > 30) & (img0 < 225)  # away from clipping
    assert abs(resid[mid].std() - 0.03) < 0.006
    np.testing.assert_array_equal(img3, syn.capture_frame(street, rig, traj, 2, 0, noisy)[0])


# ---------------------------------------------------------------- bad input


def test_bad_names_and_sizes_raise(street):
    with pytest.raises(ValueError, match="street, aerial"):
        syn.build_scene("forest", 0)
    with pytest.raises(ValueError, match="front3, helmet5, drone2"):
        syn.make_rig("octopus", 0)
    with pytest.raises(ValueError, match="positive"):
        syn.make_rig("front3", 0, 0, 240)
    with pytest.raises(ValueError, match="positive"):
        syn.trajectory(street, 0)
    with pytest.raises(ValueError, match="positive"):
        syn.render_view(street, np.eye(4), (50, 50, 16, 12), 32, -1)
    rig = syn.make_rig("front3", 0, W, H)
    with pytest.raises(ValueError, match="3 cameras"):
        syn.write_scene("/nonexistent", street, rig, syn.trajectory(street, 2),
                        syn.CaptureOptions(exposure_gains=(1.0, 1.0)))


def test_cli_rejects_unknown_scene_and_bad_frames(tmp_path):
    for args in (["--scene", "forest"], ["--frames", "0"]):
        res = subprocess.run([sys.executable, "-m", "experiments.make_scene", "--out",
                              str(tmp_path), *args], capture_output=True, text=True,
                             env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert res.returncode != 0
        assert "valid scenes" in res.stderr or "must be positive" in res.stderr


# ---------------------------------------------------------------- slow: full sizes


@pytest.mark.slow
@pytest.mark.parametrize("scene, rig", [("street", "front3"), ("street", "helmet5"),
                                        ("aerial", "drone2")])
def test_cli_writes_full_layout(tmp_path, scene, rig):
    res = subprocess.run([sys.executable, "-m", "experiments.make_scene", "--scene", scene,
                          "--rig", rig, "--frames", "6", "--out", str(tmp_path)],
                         capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    k = len(syn.make_rig(rig).camera_names)
    assert summary["images"] == 6 * k
    for c in range(k):
        assert len(os.listdir(tmp_path / f"cam{c}")) == 6
