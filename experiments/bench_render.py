"""Benchmark `jaxrig.render`: one JSON line per case.

python -m experiments.bench_render --street320 DIR --street960 DIR2 [--cases a,b] [--repeats 5]

``--compact`` renders with ``max_visible`` (visible-Gaussian compaction, see
`jaxrig.render.render_rig`) at the power-of-two bucket of the view's visible count.

Scenes are read from the on-disk layout of ``experiments.make_scene`` (images, GT depth,
intrinsics, TUM poses); missing folders are generated with it. Gaussians are placed on
the scene's surfaces by unprojecting the GT depth of random pixels (colour from the
image as the SH DC term, degree 3; scale from depth/focal and the sample spacing;
random orientation; opacity ~0.5). Fields: case, width, height, n_gaussians, fwd_ms,
fwd_bwd_ms (value_and_grad of an L1 loss w.r.t. all Gaussian fields and the pose),
compile_s (fwd+bwd), temp_mib (XLA temp of fwd+bwd), truncated_pixels, plus the
bounding-box intersection count (the capacity needed), the busiest tile and the machine
load. Times are the min over ``--repeats`` runs, as wall time and as this process's CPU
time (``*_cpu_ms``; XLA runs these loops on one thread, so on a machine shared with other
jobs the CPU time is the better estimate of the unloaded wall time).
"""

import json
import os
import subprocess
import sys
import time

import numpy as np
from absl import app, flags

_S320 = flags.DEFINE_string("street320", "/tmp/jaxrig_bench/street320", "320x240 street scene")
_S960 = flags.DEFINE_string("street960", "/tmp/jaxrig_bench/street960", "960x540 street scene")
_CASES = flags.DEFINE_string("cases", "320x240_20k,320x240_100k,960x540_200k,320x240_street", "")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed runs per figure (min reported)")
_TILE = flags.DEFINE_integer("tile", 8, "render(tile_size=)")
_CHUNK = flags.DEFINE_integer("chunk", 32, "render(chunk=)")
_BATCH = flags.DEFINE_integer("batch", 32, "render(batch=)")
_COMPACT = flags.DEFINE_bool("compact", False, "render(max_visible=): the power-of-two bucket "
                             "of the view's visible count (visible-Gaussian compaction)")

# case: (scene flag, frames used for insertion (None: the rendered view only), N)
_SPECS = {
    "320x240_20k": ("s320", None, 20_000),
    "320x240_100k": ("s320", None, 100_000),
    "960x540_200k": ("s960", None, 200_000),
    "320x240_street": ("s320", 24, 250_000),
}
_VIEW = (1, 0)  # rendered view: cam1 (forward-looking, central) at frame 0


def _ensure(path, w, h, frames):
    if not os.path.exists(os.path.join(path, "gt", "intrinsics.json")):
        subprocess.run([sys.executable, "-m", "experiments.make_scene", "--scene", "street",
                        "--rig", "front3", "--frames", str(frames), "--width", str(w),
                        "--height", str(h), "--seed", "0", "--out", path], check=True)
    return path


def _view(path, cam, frame):
    import imageio.v3 as iio

    from jaxrig.io.tum import read_tum

    intr = json.load(open(os.path.join(path, "gt", "intrinsics.json")))[f"cam{cam}"]
    img = iio.imread(os.path.join(path, f"cam{cam}", f"{frame:06d}.png"))[..., :3] / 255.0
    depth = np.load(os.path.join(path, "gt", "depth", f"cam{cam}", f"{frame:06d}.npy"))
    wfc = read_tum(os.path.join(path, "gt", f"cam{cam}.txt")).matrices()[frame]
    return img, depth, np.array([intr[k] for k in ("fx", "fy", "cx", "cy")]), wfc


def _gaussians(path, frames, n, rng):
    import jax.numpy as jnp

    from jaxrig.gaussians import Gaussians

    views = [_VIEW] if frames is None else [(c, f) for f in range(frames) for c in range(3)]
    parts = []
    for cam, frame in views:
        img, depth, (fx, fy, cx, cy), wfc = _view(path, cam, frame)
        h, w = depth.shape
        m = int(np.ceil(n / len(views)))
        v, u = rng.integers(0, h, m * 2), rng.integers(0, w, m * 2)
        ok = np.isfinite(depth[v, u])
        v, u = v[ok][:m], u[ok][:m]
        d = depth[v, u]
        du, dv = rng.uniform(-0.5, 0.5, (2, len(u)))  # jitter inside the pixel
        pc = np.stack([(u + 0.5 + du - cx) / fx * d, (v + 0.5 + dv - cy) / fy * d, d], -1)
        pw = pc @ wfc[:3, :3].T + wfc[:3, 3]
        spacing = np.sqrt(h * w / m)  # pixels between samples
        scale = (d / fx * spacing * 0.5)[:, None] * rng.uniform(0.5, 1.5, (len(u), 3))
        parts.append((pw, np.log(scale), img[v, u]))
    means, ls, rgb = (np.concatenate(x)[:n] for x in zip(*parts, strict=True))
    k = len(means)
    sh = np.zeros((k, 16, 3))
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814
    sh[:, 1:] = rng.normal(0, 0.02, (k, 15, 3))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Gaussians(f32(means), f32(ls), f32(rng.normal(size=(k, 4))),
                     f32(rng.normal(0, 0.5, k)), f32(sh), jnp.ones((k,), bool))


def _time(fn, *args):
    import jax

    out = jax.block_until_ready(fn(*args))
    best, cpu = np.inf, np.inf
    for _ in range(_REPEATS.value):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return best * 1e3, cpu * 1e3, out


def main(_):
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jaxlie

    from experiments.common import setup_jax
    from jaxrig.render import count_intersections, project_gaussians, render, visible_bucket

    setup_jax()
    paths = {"s320": (_S320.value, 320, 240, 24), "s960": (_S960.value, 960, 540, 1)}
    for case in _CASES.value.split(","):
        key, frames, n = _SPECS[case]
        path = _ensure(*paths[key])
        g = _gaussians(path, frames, n, np.random.default_rng(0))
        img, _, intr, wfc = _view(path, *_VIEW)
        h, w = img.shape[:2]
        pose = jaxlie.SE3.from_matrix(jnp.asarray(np.linalg.inv(wfc), jnp.float32))
        intr, target = jnp.asarray(intr, jnp.float32), jnp.asarray(img, jnp.float32)
        per_tile = count_intersections(g, pose, intr, w, h, tile_size=_TILE.value, per_tile=True)
        need = int(jnp.sum(per_tile))
        sizes = dict(tile_size=_TILE.value, chunk=_CHUNK.value, batch=_BATCH.value,
                     max_intersections=-(-int(need * 1.05 + 1) // 4096) * 4096)
        if _COMPACT.value:
            nvis = int(jnp.sum(project_gaussians(g, pose, intr, w, h)[2]))
            sizes["max_visible"] = visible_bucket(nvis)
        fwd = jax.jit(lambda g, p, k, s=sizes, w=w, h=h: render(g, p, k, w, h, **s))

        def loss(g, delta, p, k, target, s=sizes, w=w, h=h):
            return jnp.mean(jnp.abs(render(g, p, k, w, h, pose_delta=delta, **s).rgb - target))

        args = (g, jnp.zeros(6), pose, intr, target)
        t0 = time.perf_counter()
        vg = eqx.filter_value_and_grad(loss)
        compiled = jax.jit(lambda *a, vg=vg: vg(*a)).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        temp = compiled.memory_analysis().temp_size_in_bytes / 2**20
        fwd_ms, fwd_cpu, out = _time(fwd, g, pose, intr)
        fb_ms, fb_cpu, _ = _time(compiled, *args)
        print(json.dumps(dict(
            case=case, width=w, height=h, n_gaussians=int(g.capacity), fwd_ms=round(fwd_ms, 1),
            fwd_bwd_ms=round(fb_ms, 1), fwd_cpu_ms=round(fwd_cpu, 1),
            fwd_bwd_cpu_ms=round(fb_cpu, 1), compile_s=round(compile_s, 1), temp_mib=round(temp, 1),
            truncated_pixels=int(out.truncated_pixels), intersections=need,
            visible=int(out.visible.sum()), max_tile=int(jnp.max(per_tile)),
            max_visible=sizes.get("max_visible"),
            load=round(os.getloadavg()[0], 2))), flush=True)


if __name__ == "__main__":
    app.run(main)
