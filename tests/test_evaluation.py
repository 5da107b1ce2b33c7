"""Evaluation harness: hold rule, metrics plumbing, pose alignment, table writers, plots.

Oracles: closed-form holds, scikit-image SSIM and the PSNR formula, a known Sim(3)
applied to a trajectory (recovered exactly), projection of the same world point
through both frames, and fabricated run records whose table cells are known.
"""

from __future__ import annotations

import copy
import csv
import math
import os

import numpy as np
import pytest

from jaxrig import evaluation as ev
from jaxrig.io.tum import quat_xyzw_to_matrix


def test_split_timesteps_and_hold_rule():
    train, test = ev.split_timesteps(20, 8, 4)
    assert test == [4, 12] and len(train) == 18 and not set(train) & set(test)
    assert ev.split_timesteps(5, 0)[1] == [] and ev.split_timesteps(5, 0)[0] == list(range(5))
    assert ev.is_held_out(12, 8, 4) and not ev.is_held_out(13, 8, 4)
    assert ev.split_timesteps(9, 4, 6)[1] == [2, 6]  # offset taken modulo every
    with pytest.raises(ValueError):
        ev.split_timesteps(5, -1)


def test_image_metrics_against_references():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    gt = rng.integers(0, 256, (32, 40, 3), dtype=np.uint8)
    render = np.clip(gt / 255.0 + rng.normal(0, 0.05, gt.shape), 0, 1).astype(np.float32)
    res = ev.make_image_metrics("alex")(render, gt)
    g = gt.astype(np.float64) / 255
    mse = np.mean((render.astype(np.float64) - g) ** 2)
    assert res["psnr"] == pytest.approx(10 * math.log10(1 / mse), abs=1e-3)
    ref = structural_similarity(render.astype(np.float64), g, channel_axis=-1,
                                gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                data_range=1.0)
    assert res["ssim"] == pytest.approx(ref, abs=1e-4)
    assert res["lpips"] > 0
    same = ev.make_image_metrics(None)(gt, gt)
    assert same["psnr"] == math.inf and same["ssim"] == pytest.approx(1.0)
    assert math.isnan(same["lpips"])
    with pytest.raises(ValueError, match="differ"):
        ev.make_image_metrics(None)(gt, gt[:20])


def test_mean_metrics_skips_non_finite():
    rows = [{"psnr": 20.0, "ssim": 0.5}, {"psnr": math.inf, "ssim": 0.7, "lpips": 0.2}]
    m = ev.mean_metrics(rows)
    assert m["n"] == 2 and m["psnr"] == 20.0 and m["ssim"] == pytest.approx(0.6)
    assert m["lpips"] == pytest.approx(0.2)
    assert math.isnan(ev.mean_metrics([])["psnr"])


def _trajectory(n=12, seed=0):
    """``[n, 4, 4]`` world_from_cam along a curve, rotating slowly."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = 0.1 * i
        q = np.array([0.0, 0.0, np.sin(a / 2), np.cos(a / 2)])
        out[i, :3, :3] = quat_xyzw_to_matrix(q) @ quat_xyzw_to_matrix(
            np.r_[rng.normal(0, 0.02, 3), 1.0] / np.linalg.norm(np.r_[rng.normal(0, 0.02, 3), 1]))
        out[i, :3, 3] = [1.3 * i, 0.5 * np.sin(0.4 * i), 0.1 * np.cos(0.3 * i)]
    return out


def _sim3(axis_angle, t, s):
    th = np.linalg.norm(axis_angle)
    k = np.array(axis_angle) / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
    return r, np.asarray(t, np.float64), float(s)


def test_pose_metrics_recover_a_known_similarity():
    gt = _trajectory()
    r, t, s = _sim3([0.3, -0.2, 1.0], [5.0, -2.0, 1.0], 0.1)  # est world = S(gt world)
    est = {}
    for i, w in enumerate(gt):
        e = np.eye(4)
        e[:3, :3] = r @ w[:3, :3]
        e[:3, 3] = s * r @ w[:3, 3] + t
        est[i] = e
    res = ev.pose_metrics(est, gt)
    assert res["n"] == len(gt) and res["scale"] == pytest.approx(1 / s, rel=1e-9)
    assert res["ate"] < 1e-9 and res["rpe_t"] < 1e-9 and res["rpe_r"] < 1e-6
    # A 10 cm error on one pose shows up as ATE ~ 0.1 / sqrt(n) (alignment absorbs a bit).
    est[5] = est[5].copy()
    est[5][:3, 3] += s * r @ np.array([0.0, 0.1, 0.0])
    res = ev.pose_metrics(est, gt)
    assert 0.5 * 0.1 / math.sqrt(len(gt)) < res["ate"] < 0.1 / math.sqrt(len(gt)) + 1e-9
    assert math.isnan(ev.pose_metrics({0: gt[0], 1: gt[1]}, gt)["ate"])


def test_gt_pose_in_estimate_projects_the_same_point():
    gt = _trajectory(3)
    r, t, s = _sim3([0.1, 0.5, -0.2], [1.0, 2.0, 3.0], 2.5)  # x_gt = s R x_est + t
    x_est = np.array([4.0, 1.0, -0.5])
    x_gt = ev.apply_sim3(x_est, r, t, s)
    cam_from_world_est = ev.gt_pose_in_estimate(gt, r, t, s)
    for i in range(3):
        c_gt = np.linalg.inv(gt[i]) @ np.r_[x_gt, 1.0]
        c_est = cam_from_world_est[i] @ np.r_[x_est, 1.0]
        np.testing.assert_allclose(c_gt[:3] / c_gt[2], c_est[:3] / c_est[2], atol=1e-9)
        np.testing.assert_allclose(c_gt[:3], s * c_est[:3], atol=1e-9)
    # Fitted from positions, the alignment recovers the similarity.
    pts = np.random.default_rng(1).normal(0, 3, (10, 3))
    r2, t2, s2 = ev.align_sim3(pts, ev.apply_sim3(pts, r, t, s))
    np.testing.assert_allclose(r2, r, atol=1e-9)
    assert s2 == pytest.approx(s)


def test_novel_view_pose_in_the_estimate_world():
    from jaxrig.io.synthetic.novel_views import NovelView, central_from_view

    w = _trajectory(2)[1]
    c_from_v = central_from_view(NovelView("v", yaw_deg=15.0, lateral_m=0.5))
    expect = np.linalg.inv(w @ c_from_v)
    np.testing.assert_allclose(ev.novel_view_pose(np.linalg.inv(w), c_from_v, 1.0), expect,
                               atol=1e-12)
    # In an estimate world scaled by 0.1, the camera centre moves 0.05 units.
    est = np.linalg.inv(w).copy()
    est[:3, 3] *= 0.1
    got = np.linalg.inv(ev.novel_view_pose(est, c_from_v, 0.1))
    np.testing.assert_allclose(got[:3, 3], 0.1 * (w @ c_from_v)[:3, 3], atol=1e-12)


# ------------------------------------------------------------------ pose stream


def test_pose_stream_replays_exactly_what_was_recorded(tmp_path):
    """Record the (stand-in) bootstrap / tracker calls, then replay them: the same
    objects come back in the same order and neither is called again; no module is
    patched (the pipeline gets the stream's `Tracker`)."""
    from jaxrig import bootstrap as bs
    from jaxrig import pipeline as pl

    calls = []

    def fake_boot(images, cfg, names):
        calls.append(("boot", len(images[0])))
        return {"status": "ok", "n": len(images[0])}

    def fake_init(res, images, cfg, names):
        calls.append(("init",))
        return ["track-state"]

    def fake_track(state, images, t, config):
        calls.append(("track", t))
        return state + [t], {"t": t, "pose": np.eye(4) * (t + 1)}

    fake = pl.Tracker(bootstrap=fake_boot, init_tracking=fake_init, track=fake_track)
    path = str(tmp_path / "stream.pkl")

    def drive(tracker):
        outs = [tracker.bootstrap([[0] * 8], None, ()), tracker.bootstrap([[0] * 12], None, ())]
        state = tracker.init_tracking(outs[-1], None, None, None)
        for t in (12, 13, 14):
            state, out = tracker.track(copy.deepcopy(state), None, t, None)
            outs.append(out)
        return outs

    boot_before = bs.bootstrap
    with ev.pose_stream(path, "record", "k1", tracker=fake) as (tracker, info):
        recorded = drive(tracker)
    assert [c[0] for c in calls] == ["boot", "boot", "init", "track", "track", "track"]
    assert set(info["ms"]) == {"bootstrap", "init_tracking", "track"}
    assert bs.bootstrap is boot_before  # nothing patched
    assert pl.Tracker().bootstrap is pl._bootstrap
    calls.clear()
    with ev.pose_stream(path, "replay", "k1") as (tracker, _):
        replayed = drive(tracker)
    assert calls == []
    assert len(replayed) == len(recorded)
    for a, b in zip(replayed, recorded, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(ValueError, match="another run"), ev.pose_stream(path, "replay", "k2"):
        pass
    with (pytest.raises(ValueError, match="not tracked"),
          ev.pose_stream(path, "replay", "k1") as (tracker, _)):
        tracker.track(None, None, 99, None)


# --------------------------------------------------------------------- table writers


def _record(scene, method, psnr, **extra):
    rec = {"scene": scene, "method": method, "status": "ok", "seconds": 75.5, "cameras": 3,
           "test": {"psnr": psnr, "ssim": 0.6, "lpips": 0.4, "n": 6},
           "novel": {"psnr": psnr - 3, "ssim": 0.5, "lpips": 0.5, "n": 9},
           "pose": {"ate": 0.05, "rpe_t": 0.02, "rpe_r": 0.3, "n": 10, "scale": 1.0},
           "stage_ms": {"features_tracking": 30.0, "depth": 60.0, "insertion": 90.0,
                        "optimization": 300.0, "scheduling": 3.0},
           "gaussians": {"avg": 1000.5, "peak": 2000, "final": 1900},
           "memory_mb": {"peak_rss": 900.0, "state": 12.0},
           "series": {"timestep": [0, 1, 2], "psnr": [15.0, 17.0, None],
                      "gaussians": [100, 200, 300]},
           "trajectory": {"gt": {"cam1": [[0, 0, 0], [1, 0, 0], [2, 0.1, 0]]},
                          "est": {"cam1": [[0, 0, 0], [1.1, 0, 0], [2, 0.2, 0]]}}}
    rec.update(extra)
    return rec


@pytest.fixture()
def records():
    scenes = ("street:front3", "aerial:drone2")
    recs = [_record(s, m, 20.0 + i) for s in scenes
            for i, m in enumerate(("mono", "sequential", "full", "single_ba", "no_camera_align",
                                   "no_scheduling", "no_merging"))]
    recs.append({"scene": "street:front3", "method": "pycolmap", "status": "ok", "seconds": 40.0,
                 "pose": {"ate": 0.01, "rpe_t": 0.005, "rpe_r": 0.1, "n": 12, "scale": 1.0}})
    recs.append({"scene": "aerial:drone2", "method": "pycolmap",
                 "status": "error: 2 of 24 images registered"})
    return recs


def test_write_tables_layout_and_values(records, tmp_path):
    out = ev.write_tables(records, str(tmp_path))
    assert set(out) == {"table1_nvs", "table1b_novel_views", "table2_poses", "table3_timing",
                        "table4_ablations", "table5_memory"}
    t1 = out["table1_nvs"].splitlines()
    header = t1[2]
    assert header.startswith("| Method | street:front3 PSNR↑ | street:front3 SSIM↑ |")
    assert header.count("|") == 1 + 1 + 2 * 4
    full = next(line for line in t1 if line.startswith("| jaxrig full"))
    assert full.split("|")[2].strip() == "22.00" and "00:01:15.5" in full
    assert "| 19.00 |" in next(line for line in out["table1b_novel_views"].splitlines()
                               if line.startswith("| jaxrig full"))
    assert "compile" not in out["table1_nvs"]  # no compile_s in these records
    records[2]["compile_s"] = 41.6
    assert "compile seconds, all threads: street:front3 / full 42 s" in ev.to_markdown(
        ev.table_nvs(records, ["street:front3"]))
    # Table 2: pycolmap failing on one scene gives dashes and a note.
    t2 = out["table2_poses"]
    col_row = next(line for line in t2.splitlines() if line.startswith("| COLMAP"))
    assert col_row.split("|")[1:-1][1:4] == [" 0.005 ", " 0.100 ", " 0.010 "]
    assert col_row.split("|")[1:-1][4:7] == [" — ", " — ", " — "]
    assert "aerial:drone2 / pycolmap: error: 2 of 24 images registered" in t2
    # Table 3: per camera = per keyframe / K, and the totals.
    t3 = out["table3_timing"].splitlines()
    opt_row = next(line for line in t3 if line.startswith("| Optimization"))
    assert "| 300.0 | 100.0 |" in opt_row
    total = next(line for line in t3 if line.startswith("| Per keyframe"))
    assert "| 483.0 | 161.0 |" in total
    # Table 4 rows in the paper's order, full last; Table 5 two rows.
    t4 = [line.split("|")[1].strip() for line in out["table4_ablations"].splitlines()
          if line.startswith("| ") and "Method" not in line]
    assert t4 == ["Single BA", "w/o camera align", "w/o scheduling", "w/o merging",
                  "jaxrig full (rig)"]
    t5 = out["table5_memory"]
    assert "| w/o Merging | 1000.5 | 2000 | 900.0 |" in t5
    # CSV: same grid, full precision, empty for missing.
    with open(tmp_path / "table2_poses.csv") as f:
        grid = list(csv.reader(f))
    assert grid[0][0] == "Method" and len(grid[0]) == 7 and len(grid) == 5
    colmap = next(r for r in grid if r[0].startswith("COLMAP"))
    assert colmap[1:4] == ["0.005", "0.1", "0.01"] and colmap[4:] == ["", "", ""]
    assert (tmp_path / "tables.md").read_text().count("**Table") == 6


def test_tables_with_missing_runs(tmp_path):
    recs = [_record("street:front3", "full", 21.0, coverage={"test": [3, 6], "novel": [9, 9]}),
            {"scene": "street:front3", "method": "mono", "status": "error: lost at t=5"}]
    out = ev.write_tables(recs, str(tmp_path))
    assert "partial: street:front3 / full scored 3 of 6 views" in out["table1_nvs"]
    assert "partial" not in out["table1b_novel_views"]
    assert "street:front3 / mono: error: lost at t=5" in out["table1_nvs"]
    assert "street:front3 / sequential: not run" in out["table1_nvs"]
    assert "street:front3 / no_merging: not run" in out["table5_memory"]


@pytest.mark.parametrize("backend", ["matplotlib", "cv2"])
def test_write_plots(records, tmp_path, monkeypatch, backend):
    import builtins

    import cv2

    if backend == "cv2":  # matplotlib "not installed": the OpenCV fallback draws
        real_import = builtins.__import__

        def fake_import(name, *args, **kwargs):
            if name.startswith("matplotlib"):
                raise ImportError(name)
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", fake_import)
    paths = ev.write_plots(records, str(tmp_path), scenes=["street:front3"])
    assert len(paths) == 3
    for p in paths:
        img = cv2.imread(p)
        assert img is not None and img.shape[0] > 100 and img.std() > 1, p
    names = sorted(os.path.basename(p) for p in paths)
    assert names == ["street_front3_gaussians.png", "street_front3_psnr.png",
                     "street_front3_trajectories.png"]


# ------------------------------------------------------------------- one real run


@pytest.mark.slow
@pytest.mark.parametrize("method", ["full", "mono", "sequential"])
def test_tiny_real_run_record_and_tables(tmp_path_factory, method):
    """The real pipeline (GT poses, tiny scene) through `run_method` and the writers."""
    from jaxrig.io.builtin import ensure_synthetic_scene
    from jaxrig.io.synthetic.novel_views import DEFAULT_VIEWS, ensure_novel_views

    cache = str(tmp_path_factory.getbasetemp() / "scenes")
    path, _ = ensure_synthetic_scene(cache, "street", "front3", 10, 96, 72, 0)
    ensure_novel_views(path, [4], [v for v in DEFAULT_VIEWS if v.name in ("yaw+15", "wide")])
    settings = ev.RunSettings(pose_source="gt", test_every=8, test_offset=4,
                              iters_per_keyframe=2, views=("yaw+15", "wide"))
    rec = ev.run_method(path, "street:front3", method, settings)
    assert rec["status"] == "ok" and rec["keyframes"] >= 1
    n_test = 3  # timestep 4, all three cameras
    assert rec["test"]["n"] == n_test and 5 < rec["test"]["psnr"] < 60
    assert 0 < rec["test"]["lpips"] < 1 and 0 < rec["test"]["ssim"] <= 1
    assert rec["novel"]["n"] == 2 and set(rec["novel_by_view"]) == {"yaw+15", "wide"}
    # GT poses (keyframe poses are then refined by the joint optimisation: a few mm).
    assert rec["pose"]["ate"] < 0.05 and rec["pose"]["scale"] == pytest.approx(1.0, abs=0.02)
    assert rec["gaussians"]["peak"] >= rec["gaussians"]["final"] > 0
    out = ev.write_tables([rec], str(tmp_path_factory.mktemp("tables")))
    assert "not available" not in out["table1_nvs"].split(ev.METHOD_LABELS[method])[1].split(
        "\n")[0]
