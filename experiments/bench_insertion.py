"""Benchmark depth + insertion + merging (issue 6) on a synthetic rig scene, GT poses given.

python -m experiments.bench_insertion [--scene DIR] [--frames 24] [--repeats 3]

The scene (default street/front3 320x240, 24 frames) is generated with
``experiments.make_scene`` when missing. Every frame is a keyframe. For keyframe t and
camera k the plane sweep uses the previous two keyframes of camera k and the other
cameras at t (padded with ``src_valid`` so one compilation serves all). Then the whole
timestep is inserted with the render of the current model as Ĩ, once with merging and
once without, keyframe after keyframe.

JSON lines (one per figure):
  depth        median |d − d_gt| / d_gt on confident pixels; coverage = confident
               fraction of *textured* pixels, textured = P(I) >= tau_a (the LoG insertion
               test itself, i.e. the pixels insertion wants) with finite GT depth; also
               the coverage on textured pixels that also have 2-D structure (smallest
               structure-tensor eigenvalue over the 7x7 patch >= 1e-3: not an edge along
               which stereo is ambiguous), and the share of confident pixels off by > 10 %;
               ``*_from_t2``: only keyframes that have all their temporal sources.
  gaussians    alive Gaussians after the sequence with and without merging; reduction.
  timing       warm per camera-keyframe: depth_ms, insert_ms (sampling + merging, one
               timestep / K) and their sum: min and median over keyframes (wall), the
               process CPU time (both cores summed: steadier on a shared machine; min and
               median), `uptime`.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import time

import numpy as np
from absl import app, flags

_SCENE = flags.DEFINE_string("scene", "/tmp/jaxrig_bench/street_front3_320", "scene folder")
_FRAMES = flags.DEFINE_integer("frames", 24, "keyframes used (from frame 0)")
_MAX_SAMPLES = flags.DEFINE_integer("max_samples", 4096, "per-camera sample buffer")
_PREV = flags.DEFINE_integer("prev", 2, "previous keyframes of the same camera as sources")


def _load():
    return os.popen("uptime").read().strip()


def _ensure_scene(path: str) -> None:
    if os.path.isfile(os.path.join(path, "rig.json")):
        return
    cmd = [sys.executable, "-m", "experiments.make_scene", "--scene", "street", "--rig",
           "front3", "--frames", "24", "--width", "320", "--height", "240", "--seed", "0",
           "--out", path]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def _min_eig(gray: np.ndarray, r: int = 3) -> np.ndarray:
    import scipy.ndimage as ndi

    gx = ndi.sobel(gray, 1) / 8.0
    gy = ndi.sobel(gray, 0) / 8.0
    k = 2 * r + 1
    a = ndi.uniform_filter(gx * gx, k)
    b = ndi.uniform_filter(gx * gy, k)
    c = ndi.uniform_filter(gy * gy, k)
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)


def main(argv):
    del argv
    import cv2
    import jax
    import jax.numpy as jnp
    import jaxlie

    from experiments.common import setup_jax
    from jaxrig import depth as D
    from jaxrig import sampling as S
    from jaxrig.gaussians import Gaussians
    from jaxrig.io import read_ground_truth
    from jaxrig.render import render

    setup_jax()
    root = _SCENE.value
    _ensure_scene(root)
    gt = read_ground_truth(root)
    names = sorted(gt.intrinsics)
    ncam = len(names)
    w, h = gt.image_sizes[names[0]]
    frames = min(_FRAMES.value, len(gt.trajectories[names[0]].matrices()))
    cfg = S.InsertConfig(max_samples=_MAX_SAMPLES.value)
    intr = np.stack([np.asarray(gt.intrinsics[c], np.float32) for c in names])
    cfw = {c: np.linalg.inv(gt.trajectories[c].matrices()).astype(np.float32) for c in names}

    @functools.cache
    def image(c, i):
        p = os.path.join(root, c, f"{i:06d}.png")
        return cv2.imread(p, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0

    sweep = jax.jit(D.plane_sweep_depth)
    n_src = _PREV.value + ncam - 1
    depth_cpu_ms = []
    full = [0, 0, []]
    depth_ms, errs, cov_tex, cov_2d, n_conf, n_tex, n_2d, n_bad = [], [], 0, 0, 0, 0, 0, 0
    log_prob = jax.jit(S.log_probability)
    depths = {}
    for t in range(frames):
        for k, c in enumerate(names):
            srcs, valid = [], []
            for j in range(1, _PREV.value + 1):
                tt = max(t - j, 0)
                srcs.append((c, tt))
                valid.append(t - j >= 0)
            for c2 in names:
                if c2 != c:
                    srcs.append((c2, t))
                    valid.append(True)
            si = np.stack([image(a, i) for a, i in srcs])
            sk = np.stack([intr[names.index(a)] for a, _ in srcs])
            rel = np.stack([cfw[a][i] @ np.linalg.inv(cfw[c][t]) for a, i in srcs])
            args = (image(c, t), intr[k], si, sk, rel.astype(np.float32))
            t0, c0 = time.perf_counter(), time.process_time()
            res = jax.block_until_ready(sweep(*args, src_valid=np.asarray(valid)))
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if t > 0 or k > 0:
                depth_ms.append(dt * 1e3)
                depth_cpu_ms.append(dc * 1e3)
            depths[t, k] = res
            g = gt.depth(c, t)
            fin = np.isfinite(g)
            v = np.asarray(res.valid) & fin
            d = np.asarray(res.depth)
            e = np.abs(d[v] - g[v]) / g[v]
            errs.append(e)
            n_bad += int((e > 0.1).sum())
            n_conf += int(v.sum())
            tex = (np.asarray(log_prob(image(c, t))) >= cfg.tau_a) & fin
            tex2 = tex & (_min_eig(np.asarray(D.to_gray(image(c, t)))) >= 1e-3)
            cov_tex += int((tex & v).sum())
            n_tex += int(tex.sum())
            if t >= _PREV.value:  # all temporal sources exist
                full[0] += int((tex & v).sum())
                full[1] += int(tex.sum())
                full[2].append(e)
            cov_2d += int((tex2 & v).sum())
            n_2d += int(tex2.sum())
    assert len(depth_ms) == frames * ncam - 1
    e = np.concatenate(errs)
    print(json.dumps({
        "figure": "depth", "scene": root, "frames": frames, "cameras": ncam,
        "sources": n_src, "median_abs_rel_err": round(float(np.median(e)), 4),
        "p90_abs_rel_err": round(float(np.percentile(e, 90)), 4),
        "confident_over_10pct": round(n_bad / max(n_conf, 1), 4),
        "coverage_textured": round(cov_tex / max(n_tex, 1), 4),
        "coverage_textured_2d": round(cov_2d / max(n_2d, 1), 4),
        "coverage_textured_from_t2": round(full[0] / max(full[1], 1), 4),
        "median_abs_rel_err_from_t2": round(float(np.median(np.concatenate(full[2]))), 4),
        "textured_px_per_view": round(n_tex / (frames * ncam), 1),
        "confident_px_fraction": round(n_conf / (frames * ncam * w * h), 4),
    }), flush=True)

    ren = jax.jit(render, static_argnames=("width", "height"))
    ins = jax.jit(S.insert_timestep, static_argnames=("config",))
    results, ins_ms, ins_cpu_ms = {}, [], []
    for merge in (True, False):
        c_cfg = S.InsertConfig(max_samples=cfg.max_samples, merge=merge)
        g = Gaussians.empty(4 * cfg.max_samples * ncam)
        totals = {"grows": 0}
        for t in range(frames):
            imgs = np.stack([image(c, t) for c in names])
            poses = np.stack([cfw[c][t] for c in names])
            renders = []
            for k in range(ncam):
                pose = jaxlie.SE3.from_matrix(jnp.asarray(poses[k]))
                r = ren(g, pose, jnp.asarray(intr[k]), width=w, height=h)
                renders.append(np.asarray(r.rgb))
            dk = [depths[t, k] for k in range(ncam)]
            args = (imgs, poses, intr, np.stack(renders),
                    np.stack([np.asarray(x.depth) for x in dk]),
                    np.stack([np.asarray(x.confidence) for x in dk]),
                    np.stack([np.asarray(x.valid) for x in dk]))
            cap = g.capacity
            t0, c0 = time.perf_counter(), time.process_time()
            g, cnt = S.insert_with_growth(
                functools.partial(ins, config=c_cfg), g, *args, num_cameras=ncam,
                max_samples=cfg.max_samples,
            )
            jax.block_until_ready(g)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if merge and t > 0 and g.capacity == cap:
                ins_ms.append(dt * 1e3 / ncam)
                ins_cpu_ms.append(dc * 1e3 / ncam)
            for f in ("candidates", "no_depth", "capped", "sampled", "merged", "replaced",
                      "rejected_tau_d", "inserted", "dropped_capacity"):
                totals[f] = totals.get(f, 0) + int(np.asarray(getattr(cnt, f)).sum())
            totals["grows"] += int(cnt.grows)
        totals["alive"] = int(np.asarray(g.alive).sum())
        totals["capacity"] = g.capacity
        results[merge] = totals
    red = 1.0 - results[True]["alive"] / max(results[False]["alive"], 1)
    print(json.dumps({
        "figure": "gaussians", "frames": frames, "merge": results[True],
        "no_merge": results[False], "reduction": round(red, 4),
    }), flush=True)
    dm, im = np.asarray(depth_ms), np.asarray(ins_ms)
    tot = dm[-len(im):] + im if len(im) else dm
    print(json.dumps({
        "figure": "timing", "width": w, "height": h, "sources": n_src,
        "depth_ms_min": round(float(dm.min()), 1),
        "depth_ms_median": round(float(np.median(dm)), 1),
        "insert_ms_per_camera_min": round(float(im.min()), 1) if len(im) else None,
        "insert_ms_per_camera_median": round(float(np.median(im)), 1) if len(im) else None,
        "total_ms_per_camera_keyframe_min": round(float(dm.min() + im.min()), 1)
        if len(im) else None,
        "total_ms_median": round(float(np.median(tot)), 1),
        "depth_cpu_ms_min": round(float(min(depth_cpu_ms)), 1),
        "depth_cpu_ms_median": round(float(np.median(depth_cpu_ms)), 1),
        "insert_cpu_ms_per_camera_min": round(float(min(ins_cpu_ms)), 1) if ins_cpu_ms else None,
        "insert_cpu_ms_per_camera_median": round(float(np.median(ins_cpu_ms)), 1)
        if ins_cpu_ms else None,
        "total_cpu_ms_median": round(float(np.median(depth_cpu_ms) + np.median(ins_cpu_ms)), 1)
        if ins_cpu_ms else None,
        "uptime": _load(),
    }), flush=True)


if __name__ == "__main__":
    app.run(main)
