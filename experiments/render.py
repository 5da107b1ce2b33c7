"""Re-render a saved reconstruction from its exports alone (no checkpoint needed).

    python -m experiments.render --workdir DIR [--out DIR/rerender] [--video]

Reads ``DIR/point_cloud.ply`` (`jaxrig.io.ply.read_ply`), ``DIR/rig.json`` (intrinsics,
image size, held-out timesteps) and ``DIR/trajectory/<cam>.txt`` (TUM, world_from_cam),
renders every held-out view to ``OUT/{t:06d}_{cam}.png`` (and with ``--video`` a
fly-through ``OUT/flythrough.mp4``), and prints one JSON line: views rendered and, when
the job's own ``DIR/renders`` exist, the largest 8-bit difference against them and the
fraction of pixels that differ by more than 1.

The PLY round trip is exact (the same poses give bit-identical renders,
``tests/test_ply.py``). The poses are not: TUM stores ``world_from_cam`` as text, and the
job's float32 ``cam_from_world`` comes back within about 1e-6. The rasterizer is not
continuous everywhere (e.g. a Gaussian's 3σ footprint crossing a tile edge jumps by up to
``e^-4.5 ≈ 1.1 %`` of its opacity), so a few pixels may differ by a few levels.
"""

import json
import os
import sys

import numpy as np
from absl import app, flags

_WORKDIR = flags.DEFINE_string("workdir", None, "a finished reconstruct workdir", required=True)
_OUT = flags.DEFINE_string("out", "", "output folder (default WORKDIR/rerender)")
_VIDEO = flags.DEFINE_bool("video", False, "also write a fly-through mp4")


def main(argv):
    del argv
    from experiments import common

    common.setup_jax()

    import imageio.v2 as imageio
    import jax.numpy as jnp
    import jaxlie

    from jaxrig.io.ply import read_ply
    from jaxrig.io.tum import read_tum
    from jaxrig.pipeline import ViewRenderer
    from jaxrig.sampling import next_capacity

    wd = os.path.abspath(_WORKDIR.value)
    out = _OUT.value or os.path.join(wd, "rerender")
    try:
        with open(os.path.join(wd, "rig.json")) as f:
            rig = json.load(f)
        names = rig["cameras"]
        trajs = {n: read_tum(os.path.join(wd, "trajectory", f"{n}.txt")) for n in names}
        g = read_ply(os.path.join(wd, "point_cloud.ply"))
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {wd} is not a finished reconstruction: {e}", file=sys.stderr)
        sys.exit(2)
    g = read_ply(os.path.join(wd, "point_cloud.ply"), capacity=next_capacity(g.capacity))
    w, h = rig["intrinsics"][names[0]]["width"], rig["intrinsics"][names[0]]["height"]
    intr = jnp.asarray([[rig["intrinsics"][n][k] for k in ("fx", "fy", "cx", "cy")]
                        for n in names], jnp.float32)
    row = {t: i for i, t in enumerate(rig["trajectory_timesteps"])}
    fn = ViewRenderer(w, h)  # exact, with a tight (tile, Gaussian) capacity

    def views(t):
        poses = [jaxlie.SE3.from_matrix(jnp.asarray(np.linalg.inv(trajs[n].matrices()[row[t]]),
                                                    jnp.float32)).wxyz_xyz for n in names]
        return (np.asarray(fn(g, jnp.stack(poses), intr)) * 255).round().astype(np.uint8)

    os.makedirs(out, exist_ok=True)
    n, diff, over, total = 0, 0, 0, 0
    for t in rig.get("test_timesteps", []):
        rgb = views(t)
        for k, name in enumerate(names):
            imageio.imwrite(os.path.join(out, f"{t:06d}_{name}.png"), rgb[k])
            ref = os.path.join(wd, "renders", f"{t:06d}_{name}.png")
            if os.path.isfile(ref):
                r = imageio.imread(ref)[:, :w]
                d = np.abs(r.astype(int) - rgb[k]).max(-1)
                diff = max(diff, int(d.max()))
                over, total = over + int((d > 1).sum()), total + d.size
            n += 1
    if _VIDEO.value:
        with imageio.get_writer(os.path.join(out, "flythrough.mp4"), fps=10, codec="libx264",
                                macro_block_size=2) as wr:
            for t in sorted(row):
                img = np.concatenate(list(views(t)), axis=1)
                wr.append_data(img[: img.shape[0] // 2 * 2, : img.shape[1] // 2 * 2])
    print(json.dumps({"views": n, "out": out, "max_abs_diff_vs_job_renders": diff,
                      "frac_pixels_over_1_vs_job_renders": over / max(total, 1),
                      "gaussians": int(np.asarray(g.alive).sum())}))


if __name__ == "__main__":
    app.run(main)
