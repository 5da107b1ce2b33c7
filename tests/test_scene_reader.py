"""Rig scene reader: layouts, streaming, stride, ground truth, and every bad input."""

import json
import os

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from jaxrig.io import scene as sc
from jaxrig.io.tum import TumTrajectory, write_tum

# imageio-ffmpeg and cv2 spawn ffmpeg; the fork+exec is harmless despite JAX's threads.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")


def _frame(i, w, h, k=0):
    """A deterministic uint8 RGB frame: colour encodes camera k and frame i."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 20 + 40 * k
    img[..., 1] = 10 + 30 * i
    img[..., 2] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    return img


def _write_images(folder, n, w, h, k=0, ext="png"):
    os.makedirs(folder, exist_ok=True)
    for i in range(n):
        cv2.imwrite(os.path.join(folder, f"{i:06d}.{ext}"), _frame(i, w, h, k)[..., ::-1])


def _write_video(path, n, w, h, k=0, fourcc="MJPG", fps=10.0):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for i in range(n):
        vw.write(_frame(i, w, h, k)[..., ::-1])
    vw.release()


def test_image_folders_stream_in_order(tmp_path):
    _write_images(tmp_path / "cam0", 5, 32, 24, 0)
    _write_images(tmp_path / "cam1", 5, 40, 20, 1)  # cameras may differ in size
    _write_images(tmp_path / "cam10", 5, 16, 16, 2, ext="jpg")
    (tmp_path / "notes.txt").write_text("ignored")
    s = sc.open_scene(tmp_path)
    assert s.names == ("cam0", "cam1", "cam10")  # natural order
    assert s.image_sizes == ((32, 24), (40, 20), (16, 16))
    assert len(s) == 5 and s.num_source_frames == 5
    frames = list(s)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    f = frames[3]
    assert f.names == s.names and f.timestamps.shape == (3,)
    np.testing.assert_allclose(f.timestamps, 3 / sc.DEFAULT_FPS)
    assert [im.shape for im in f.images] == [(24, 32, 3), (20, 40, 3), (16, 16, 3)]
    assert all(im.dtype == np.uint8 for im in f.images)
    np.testing.assert_array_equal(f.images[0], _frame(3, 32, 24, 0))  # RGB order, lossless
    assert np.abs(f.images[2].astype(int) - _frame(3, 16, 16, 2)).mean() < 4  # jpg


def test_rig_json_order_fps_timestamps_and_stride(tmp_path):
    _write_images(tmp_path / "left", 9, 16, 12, 0)
    _write_images(tmp_path / "right", 9, 16, 12, 1)
    (tmp_path / "right_times.txt").write_text(
        "# t\n" + "\n".join(f"{10 + i * 0.5}" for i in range(9))
    )
    rig = {"fps": 4.0, "cameras": ["right", {"name": "left"}], "timestamps": {}}
    rig["cameras"][0] = {"name": "right", "timestamps": "right_times.txt"}
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    s = sc.RigScene(tmp_path, stride=3)
    assert s.names == ("right", "left")
    assert len(s) == 3
    got = [(f.index, f.timestamps.tolist()) for f in s]
    assert got == [(0, [10.0, 0.0]), (3, [11.5, 0.75]), (6, [13.0, 1.5])]
    np.testing.assert_allclose(s.timestamps()[:, 1], [0.0, 0.75, 1.5])
    # target_fps picks the stride from the first camera's rate (2 fps -> 1 fps: stride 2).
    assert sc.RigScene(tmp_path, target_fps=1.0).stride == 2
    s = sc.RigScene(tmp_path, cameras=["left"], start=2, max_frames=2)
    assert [f.index for f in s] == [2, 3] and s.names == ("left",)


def test_videos_cv2_and_h264(tmp_path):
    _write_video(tmp_path / "cam0.avi", 6, 32, 24, 0, "MJPG", fps=10.0)
    _write_video(tmp_path / "cam1.mp4", 6, 48, 32, 1, "mp4v", fps=10.0)
    w = imageio_ffmpeg.write_frames(
        str(tmp_path / "cam2.mp4"), (32, 16), fps=10, codec="libx264", macro_block_size=8
    )
    w.send(None)
    for i in range(6):
        w.send(_frame(i, 32, 16, 2).tobytes())
    w.close()
    s = sc.open_scene(tmp_path, stride=2)
    assert s.names == ("cam0", "cam1", "cam2")
    assert [c.kind for c in s.cameras] == ["video"] * 3
    assert s.image_sizes == ((32, 24), (48, 32), (32, 16))
    assert [c.num_frames for c in s.cameras] == [6, 6, 6]
    frames = list(s)
    assert [f.index for f in frames] == [0, 2, 4]
    np.testing.assert_allclose(frames[1].timestamps, [0.2, 0.2, 0.2])
    for f in frames:
        for k, im in enumerate(f.images):
            want = _frame(f.index, im.shape[1], im.shape[0], k)
            # lossy codecs: compare the flat green channel that encodes the frame index
            assert abs(float(im[..., 1].mean()) - float(want[..., 1].mean())) < 8


def test_video_reader_imageio_fallback(tmp_path):
    _write_video(tmp_path / "v.mp4", 4, 32, 24, 0, "mp4v")
    r = sc._VideoReader.__new__(sc._VideoReader)
    r.path, r.pos, r._cap = str(tmp_path / "v.mp4"), 0, None
    r._gen = imageio_ffmpeg.read_frames(r.path)
    r._size = next(r._gen)["size"]
    im = r.read(2)
    assert im.shape == (24, 32, 3)
    assert abs(float(im[..., 1].mean()) - 70) < 8
    assert r.read(9) is None
    r.close()


def test_ground_truth(tmp_path):
    _write_images(tmp_path / "cam0", 3, 16, 12)
    gt = tmp_path / "gt"
    (gt / "depth" / "cam0").mkdir(parents=True)
    intr = {"cam0": {"fx": 20.0, "fy": 21.0, "cx": 8.0, "cy": 6.0, "width": 16, "height": 12}}
    (gt / "intrinsics.json").write_text(json.dumps(intr))
    mats = np.tile(np.eye(4), (3, 1, 1))
    mats[:, 0, 3] = [0.0, 1.0, 2.0]
    write_tum(gt / "cam0.txt", TumTrajectory.from_matrices(np.arange(3) / 30, mats))
    np.save(gt / "depth" / "cam0" / "000001.npy", np.full((12, 16), 3.5, np.float32))
    g = sc.read_ground_truth(tmp_path)
    np.testing.assert_array_equal(g.intrinsics["cam0"], [20, 21, 8, 6])
    assert g.image_sizes["cam0"] == (16, 12)
    np.testing.assert_allclose(g.trajectories["cam0"].positions[:, 0], [0, 1, 2])
    d = g.depth("cam0", 1)
    assert d.shape == (12, 16) and d.dtype == np.float32 and float(d[0, 0]) == 3.5
    with pytest.raises(sc.SceneNotFoundError, match="000002.npy"):
        g.depth("cam0", 2)
    np.save(gt / "depth" / "cam0" / "000002.npy", np.zeros((5, 5), np.float32))
    with pytest.raises(sc.ResolutionMismatchError, match="cam0"):
        g.depth("cam0", 2)
    with pytest.raises(sc.MissingCameraError, match="cam1"):
        sc.read_ground_truth(tmp_path, cameras=["cam0", "cam1"])
    with pytest.raises(sc.SceneNotFoundError, match="gt"):
        sc.read_ground_truth(tmp_path / "cam0")


# ------------------------------------------------------------------- bad inputs


def test_missing_scene_folder(tmp_path):
    with pytest.raises(sc.SceneNotFoundError, match="nope"):
        sc.open_scene(tmp_path / "nope")
    assert issubclass(sc.SceneNotFoundError, ValueError)


def test_empty_scene_folder(tmp_path):
    with pytest.raises(sc.SceneError, match="no cam"):
        sc.open_scene(tmp_path)


def test_missing_camera_named_in_rig_json(tmp_path):
    _write_images(tmp_path / "cam0", 2, 16, 12)
    (tmp_path / "rig.json").write_text(json.dumps({"cameras": ["cam0", "cam1"]}))
    with pytest.raises(sc.MissingCameraError, match=r"camera cam1 \(listed in .*rig.json\)"):
        sc.open_scene(tmp_path)


def test_missing_camera_asked_for(tmp_path):
    _write_images(tmp_path / "cam0", 2, 16, 12)
    with pytest.raises(sc.MissingCameraError, match="cam7"):
        sc.open_scene(tmp_path, cameras=["cam0", "cam7"])


def test_malformed_rig_json(tmp_path):
    _write_images(tmp_path / "cam0", 2, 16, 12)
    (tmp_path / "rig.json").write_text("{not json")
    with pytest.raises(sc.SceneError, match="rig.json"):
        sc.open_scene(tmp_path)


def test_different_frame_counts_warn_and_crop(tmp_path):
    _write_images(tmp_path / "cam0", 4, 16, 12, 0)
    _write_images(tmp_path / "cam1", 6, 16, 12, 1)
    _write_images(tmp_path / "cam2", 7, 16, 12, 2)
    with pytest.warns(UserWarning, match=r"common length 4") as rec:
        s = sc.open_scene(tmp_path)
    msg = str(rec[0].message)
    assert "cam1 (6 frames, 2 dropped)" in msg and "cam2 (7 frames, 3 dropped)" in msg
    assert len(s) == 4 and len(list(s)) == 4


def test_truncated_png_raises_naming_file(tmp_path):
    _write_images(tmp_path / "cam0", 4, 16, 12, 0)
    _write_images(tmp_path / "cam1", 4, 16, 12, 1)
    bad = tmp_path / "cam1" / "000002.png"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    s = sc.open_scene(tmp_path)
    it = iter(s)
    assert next(it).index == 0 and next(it).index == 1
    with pytest.raises(sc.FrameReadError, match=r"camera cam1, frame 2: .*000002\.png"):
        next(it)


def test_truncated_jpeg_and_junk_raise(tmp_path):
    _write_images(tmp_path / "cam0", 3, 16, 12, 0, ext="jpg")
    bad = tmp_path / "cam0" / "000001.jpg"
    bad.write_bytes(bad.read_bytes()[:-40])
    with pytest.raises(sc.FrameReadError, match=r"000001\.jpg"):
        list(sc.open_scene(tmp_path))
    # an unreadable first frame fails already when reading its header
    (tmp_path / "cam0" / "000000.jpg").write_bytes(b"not an image")
    with pytest.raises(sc.FrameReadError, match=r"camera cam0, frame 0: .*000000\.jpg"):
        sc.open_scene(tmp_path)


def test_skip_bad_frames_skips_timestep_for_all_cameras(tmp_path):
    _write_images(tmp_path / "cam0", 5, 16, 12, 0)
    _write_images(tmp_path / "cam1", 5, 16, 12, 1)
    bad = tmp_path / "cam0" / "000003.png"
    bad.write_bytes(bad.read_bytes()[:30])
    s = sc.open_scene(tmp_path, skip_bad_frames=True)
    with pytest.warns(UserWarning, match=r"skipping timestep 3: .*000003\.png"):
        frames = list(s)
    assert [f.index for f in frames] == [0, 1, 2, 4]
    assert all(len(f.images) == 2 for f in frames)
    np.testing.assert_array_equal(frames[3].images[1], _frame(4, 16, 12, 1))


def test_mixed_resolution_within_camera(tmp_path):
    _write_images(tmp_path / "cam0", 3, 16, 12, 0)
    cv2.imwrite(str(tmp_path / "cam0" / "000002.png"), np.zeros((10, 20, 3), np.uint8))
    s = sc.open_scene(tmp_path)
    with pytest.raises(
        sc.ResolutionMismatchError, match=r"camera cam0: frame 2 .*000002\.png.* 20x10 .* 16x12"
    ):
        list(s)


def test_zero_frame_videos(tmp_path):
    vw = cv2.VideoWriter(str(tmp_path / "cam0.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (16, 12))
    vw.release()
    with pytest.raises(sc.EmptyVideoError, match=r"camera cam0: .*zero frames.*cam0\.avi"):
        sc.open_scene(tmp_path)
    os.remove(tmp_path / "cam0.avi")
    vw = cv2.VideoWriter(str(tmp_path / "cam0.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (16, 12))
    vw.release()
    with pytest.raises(sc.EmptyVideoError, match=r"cam0\.mp4"):
        sc.open_scene(tmp_path)
    (tmp_path / "cam0.mp4").write_bytes(b"")
    with pytest.raises(sc.EmptyVideoError, match=r"cam0\.mp4"):
        sc.open_scene(tmp_path)


def test_camera_with_folder_and_video_is_ambiguous(tmp_path):
    _write_images(tmp_path / "cam0", 2, 16, 12)
    _write_video(tmp_path / "cam0.avi", 2, 16, 12)
    with pytest.raises(sc.SceneError, match="both"):
        sc.open_scene(tmp_path)


def test_short_timestamps_file(tmp_path):
    _write_images(tmp_path / "cam0", 4, 16, 12)
    (tmp_path / "t.txt").write_text("0\n1\n")
    (tmp_path / "rig.json").write_text(
        json.dumps({"cameras": [{"name": "cam0", "timestamps": "t.txt"}]})
    )
    with pytest.raises(sc.SceneError, match=r"camera cam0: .*t\.txt has 2 timestamps for 4"):
        sc.open_scene(tmp_path)


def test_truncated_video_raises_or_skips(tmp_path):
    rng = np.random.default_rng(0)
    vw = cv2.VideoWriter(str(tmp_path / "cam0.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for _ in range(8):
        vw.write(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    vw.release()
    data = (tmp_path / "cam0.avi").read_bytes()
    (tmp_path / "cam0.avi").write_bytes(data[: int(len(data) * 0.6)])
    s = sc.open_scene(tmp_path)
    assert s.cameras[0].num_frames == 8  # the header still claims 8
    with pytest.raises(sc.FrameReadError, match=r"camera cam0, frame \d: .*cam0\.avi"):
        list(s)
    with pytest.warns(UserWarning, match=r"skipping timestep \d+: .*cam0\.avi"):
        got = [f.index for f in sc.open_scene(tmp_path, skip_bad_frames=True)]
    assert 0 < len(got) < 8 and got == list(range(len(got)))


def test_relative_scene_path(tmp_path, monkeypatch):
    _write_images(tmp_path / "scene" / "cam0", 2, 16, 12)
    _write_video(tmp_path / "scene" / "cam1.avi", 2, 16, 12)
    monkeypatch.chdir(tmp_path)
    s = sc.open_scene("scene")
    assert s.names == ("cam0", "cam1") and len(list(s)) == 2


def test_rig_json_shared_timestamp_list(tmp_path):
    """The synthetic writer's form: one list of nominal times for every camera."""
    _write_images(tmp_path / "cam0", 3, 16, 12)
    _write_images(tmp_path / "cam1", 3, 16, 12)
    rig = {"cameras": ["cam0", "cam1"], "fps": 4.0, "timestamps": [5.0, 5.25, 5.5]}
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    np.testing.assert_array_equal(
        sc.open_scene(tmp_path).timestamps(), [[5.0] * 2, [5.25] * 2, [5.5] * 2]
    )
    rig["timestamps"] = [5.0, "x", 6.0]
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    with pytest.raises(sc.SceneError, match="timestamps must be numbers"):
        sc.open_scene(tmp_path)


@pytest.mark.slow
def test_reads_synthetic_scene(tmp_path):
    """The synthetic generator's output reads back with the layout's conventions."""
    import subprocess
    import sys

    out = tmp_path / "scene"
    cmd = [sys.executable, "-m", "experiments.make_scene", "--frames", "3", "--width", "64"]
    cmd += ["--height", "48", "--supersample", "1", "--workers", "1", "--out", str(out)]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True, timeout=300)
    s = sc.open_scene(out)
    g = sc.read_ground_truth(out)
    assert len(s) == 3 and set(g.intrinsics) == set(s.names)
    for f in s:
        for name, im in zip(f.names, f.images, strict=True):
            assert (im.shape[1], im.shape[0]) == g.image_sizes[name]
            assert g.depth(name, f.index).shape == im.shape[:2]
        np.testing.assert_allclose(
            f.timestamps, [g.trajectories[n].timestamps[f.index] for n in f.names]
        )
