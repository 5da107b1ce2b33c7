"""Evaluation harness: test-hold protocol, image/pose metrics, the paper's tables, plots.

Host-side (NumPy) except the image metrics, which are jitted JAX (`make_image_metrics`).

**Test hold.** Timestep t is held out for all cameras when ``t % every == offset %
every`` (`is_held_out`, `split_timesteps`); held-out images never update Gaussians.
Their poses come from tracking (`jaxrig.pipeline`); this module does not refine them
against their own image.

**Run records.** One reconstruction of one scene by one method is summarised in a
JSON-able dict, the *run record* (built by ``experiments/paper_tables.py``; every key
optional except ``scene``/``method``/``status``)::

    scene      "street:front3"            method  "full" | "mono" | "sequential" | ablation
    status     "ok" or "error: ..."        seconds wall time of the reconstruction (s)
    compile_s  XLA compile seconds in the run's process (all threads; optional)
    cameras    K                           keyframes  number of keyframes
    test       {"psnr", "ssim", "lpips", "n"}  means over held-out (timestep, camera) views
    novel      {"psnr", "ssim", "lpips", "n"}  means over the off-trajectory / wide-FOV views
    novel_by_view  {view: {"psnr", "ssim", "lpips", "n"}}
    pose       {"ate", "rpe_t", "rpe_r", "n", "scale"}  central camera, Sim(3)-aligned to GT
               (metres, metres, degrees), see `pose_metrics`
    stage_ms   {stage: mean ms per keyframe}   (the pipeline's STAGES)
    gaussians  {"avg", "peak", "final"}    live Gaussians over the keyframes
    memory_mb  {"peak_rss", "state"}       process peak RSS; bytes of the final state
    series     {"timestep": [..], "psnr": [..], "gaussians": [..]} per keyframe
    trajectory {"gt": {cam: [[x, y, z], ..]}, "est": {cam: [[x, y, z], ..]}} aligned, world
    notes      free text (what the numbers mean, what was switched)

`write_tables` turns a list of records into Markdown + CSV tables in the layout of the
paper's Tables 1-5, `write_plots` into PNG plots (matplotlib, else OpenCV).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from jaxrig import metrics as _m

__all__ = [
    "ABLATIONS",
    "BASELINES",
    "PROTOCOL",
    "RunSettings",
    "METHOD_LABELS",
    "STAGE_LABELS",
    "Table",
    "align_sim3",
    "apply_sim3",
    "gt_pose_in_estimate",
    "is_held_out",
    "make_image_metrics",
    "mean_metrics",
    "novel_view_pose",
    "pose_metrics",
    "run_method",
    "split_timesteps",
    "table_ablations",
    "table_memory",
    "table_nvs",
    "table_poses",
    "table_timing",
    "to_csv",
    "to_markdown",
    "write_plots",
    "write_tables",
]

BASELINES = ("mono", "sequential", "full")
ABLATIONS = ("single_ba", "no_camera_align", "no_scheduling", "no_merging", "full")
METHOD_LABELS = {
    "mono": "jaxrig mono (central camera only)",
    "sequential": "jaxrig sequential (streams as one sequence)",
    "full": "jaxrig full (rig)",
    "single_ba": "Single BA",
    "no_camera_align": "w/o camera align",
    "no_scheduling": "w/o scheduling",
    "no_merging": "w/o merging",
    "pycolmap": "COLMAP (pycolmap, offline)",
}
STAGE_LABELS = {
    "features_tracking": "Data loading, features & tracking (PnP+RANSAC, rig BA)",
    "depth": "Depth (plane sweep)",
    "insertion": "Redundancy-free Gaussian sampling & merging",
    "optimization": "Optimization",
    "scheduling": "Scheduling",
}
_DASH = "—"


# ------------------------------------------------------------------------ test hold


def is_held_out(t: int, every: int, offset: int = 0) -> bool:
    """Whether timestep ``t`` is held out: ``every > 0`` and ``t % every == offset % every``."""
    return every > 0 and t % every == offset % every


def split_timesteps(num: int, every: int, offset: int = 0) -> tuple[list[int], list[int]]:
    """``(train, test)`` timestep indices of ``range(num)`` under the hold rule."""
    if num < 0 or every < 0:
        raise ValueError(f"split_timesteps: need num >= 0 and every >= 0, got {num}, {every}")
    test = [t for t in range(num) if is_held_out(t, every, offset)]
    held = set(test)
    return [t for t in range(num) if t not in held], test


# -------------------------------------------------------------------- image metrics


def make_image_metrics(lpips_net: str | None = "alex") -> Callable[[np.ndarray, np.ndarray], dict]:
    """A host function ``(render, gt) -> {"psnr", "ssim", "lpips"}`` for one view.

    ``render``/``gt``: ``[H, W, 3]`` float in [0, 1] or uint8 (divided by 255). PSNR
    and SSIM are `jaxrig.metrics`' (SSIM as scikit-image's Gaussian SSIM); LPIPS is
    `jaxrig.lpips` with ``lpips_net`` (``None``: no LPIPS, the key is NaN). One jitted
    function per image shape.
    """
    import jax

    from jaxrig import lpips as _lp

    params = None if lpips_net is None else _lp.load_params(lpips_net)

    def _all(a, b):
        out = {"psnr": _m.psnr(a, b), "ssim": _m.ssim(a, b)}
        if params is not None:
            out["lpips"] = _lp.lpips_distance(params, a, b)
        return out

    fn = jax.jit(_all)

    def run(render, gt) -> dict:
        a, b = _to_unit(render), _to_unit(gt)
        if a.shape != b.shape:
            raise ValueError(f"image metrics: render {a.shape} and ground truth {b.shape} differ")
        res = {k: float(v) for k, v in fn(a, b).items()}
        res.setdefault("lpips", math.nan)
        return res

    return run


def _to_unit(img) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def mean_metrics(rows: Iterable[Mapping], keys: Sequence[str] = ("psnr", "ssim", "lpips")) -> dict:
    """Means of ``keys`` over ``rows`` (non-finite values skipped) plus ``n`` (rows)."""
    rows = list(rows)
    out: dict = {"n": len(rows)}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r and r[k] is not None and
                math.isfinite(float(r[k]))]
        out[k] = float(np.mean(vals)) if vals else math.nan
    return out


# --------------------------------------------------------------------------- poses


def align_sim3(est_positions: np.ndarray, gt_positions: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Umeyama Sim(3) ``x_gt ~= s R x_est + t`` from ``[N, 3]`` corresponding positions.

    Returns ``(R [3, 3], t [3], s)``; with fewer than 3 points or a degenerate set,
    the best translation-only / identity alignment (``s = 1``).
    """
    est = np.asarray(est_positions, np.float64).reshape(-1, 3)
    gt = np.asarray(gt_positions, np.float64).reshape(-1, 3)
    if est.shape != gt.shape:
        raise ValueError(f"align_sim3: {est.shape} vs {gt.shape}")
    try:
        if est.shape[0] < 3:
            raise ValueError
        return _m.umeyama(est, gt, with_scale=True)
    except ValueError:
        t = gt.mean(0) - est.mean(0) if est.shape[0] else np.zeros(3)
        return np.eye(3), t, 1.0


def apply_sim3(points: np.ndarray, r: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """``s R p + t`` for ``[..., 3]`` points."""
    return s * np.einsum("ij,...j->...i", r, np.asarray(points, np.float64)) + t


def gt_pose_in_estimate(world_from_cam_gt: np.ndarray, r: np.ndarray, t: np.ndarray,
                        s: float) -> np.ndarray:
    """A GT camera pose in the estimate's world, given ``x_gt = s R x_est + t``.

    Args:
      world_from_cam_gt: ``[..., 4, 4]`` GT ``world_from_cam`` (OpenCV axes).

    Returns:
      ``[..., 4, 4]`` ``cam_from_world`` in the estimate's world: ``[R_c^T R | R_c^T (t -
      t_c) / s]`` (projection is unchanged by the uniform factor ``s``).
    """
    w = np.asarray(world_from_cam_gt, np.float64)
    rc, tc = w[..., :3, :3], w[..., :3, 3]
    out = np.zeros(w.shape)
    rct = np.swapaxes(rc, -1, -2)
    out[..., :3, :3] = rct @ r
    out[..., :3, 3] = np.einsum("...ij,...j->...i", rct, t - tc) / s
    out[..., 3, 3] = 1.0
    return out


def novel_view_pose(central_from_world_est: np.ndarray, central_from_view: np.ndarray,
                    est_units_per_metre: float) -> np.ndarray:
    """``cam_from_world [4, 4]`` of a novel view in the estimate's world.

    The view sits at ``central_from_view`` (metres, OpenCV axes of the central camera)
    from the estimate's own central pose; its translation is rescaled to the
    estimate's units (``1 / s`` of `align_sim3`).
    """
    c_from_v = np.array(central_from_view, np.float64)
    c_from_v[:3, 3] *= est_units_per_metre
    return np.linalg.inv(c_from_v) @ np.asarray(central_from_world_est, np.float64)


def pose_metrics(est_world_from_cam: Mapping[int, np.ndarray],
                 gt_world_from_cam: np.ndarray, delta: int = 1) -> dict:
    """ATE / RPE of estimated camera poses against GT, after a Sim(3) alignment.

    Args:
      est_world_from_cam: ``{t: [4, 4]}`` estimated ``world_from_cam`` (any world/scale).
      gt_world_from_cam: ``[T, 4, 4]`` GT poses indexed by timestep (metres).
      delta: RPE frame step over the *sorted estimated timesteps*.

    Returns:
      ``{"ate", "rpe_t", "rpe_r", "n", "scale"}``: ATE RMSE (m), RPE translation RMSE
      (m) and rotation RMSE (deg) as evo computes them (`jaxrig.metrics`), over the
      timesteps that have an estimate; ``scale`` is the Sim(3) scale (metres per
      estimate unit). NaNs when fewer than 3 poses.
    """
    ts = sorted(t for t in est_world_from_cam if 0 <= int(t) < len(gt_world_from_cam))
    if len(ts) < 3:
        return {"ate": math.nan, "rpe_t": math.nan, "rpe_r": math.nan, "n": len(ts),
                "scale": math.nan}
    est = np.stack([np.asarray(est_world_from_cam[t], np.float64) for t in ts])
    ref = np.asarray(gt_world_from_cam, np.float64)[ts]
    try:
        aligned, scale = _m.align_poses(est, ref, "sim3")
    except ValueError:
        aligned, scale = _m.align_poses(est, ref, "none")
    ate = _m.ate_rmse(ref[:, :3, 3], aligned[:, :3, 3])
    rt, rr = _m.rpe(ref, aligned, delta)
    return {"ate": ate, "rpe_t": rt, "rpe_r": rr, "n": len(ts), "scale": float(scale)}


# --------------------------------------------------------------------------- tables


@dataclass
class Table:
    """A table: ``columns`` header, ``rows`` of cells (str/float/int/None), notes below."""

    name: str
    title: str
    columns: list[str]
    rows: list[list] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _fmt(v, digits: int) -> str:
    if v is None:
        return _DASH
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int | np.integer):
        return str(int(v))
    v = float(v)
    if not math.isfinite(v):
        return _DASH if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return f"{v:.{digits}f}"


def _hms(seconds) -> str:
    if seconds is None or not math.isfinite(float(seconds)):
        return _DASH
    s = float(seconds)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{int(h):02d}:{int(m):02d}:{sec:04.1f}"


def to_markdown(table: Table, digits: Mapping[str, int] | None = None) -> str:
    """GitHub Markdown; floats with ``digits[column suffix]`` decimals (default 3; PSNR 2)."""
    digits = dict(digits or {})

    def nd(col: str) -> int:
        for key, d in digits.items():
            if col.endswith(key):
                return d
        if "PSNR" in col:
            return 2
        if "ms" in col or "GS" in col or "MB" in col:
            return 1
        return 3

    lines = [f"**{table.title}**", "", "| " + " | ".join(table.columns) + " |",
             "|" + "|".join("---" for _ in table.columns) + "|"]
    for row in table.rows:
        cells = []
        for col, v in zip(table.columns, row, strict=True):
            cells.append(_hms(v) if "Time" in col and not isinstance(v, str) else _fmt(v, nd(col)))
        lines.append("| " + " | ".join(cells) + " |")
    for n in table.notes:
        lines += ["", n]
    return "\n".join(lines) + "\n"


def to_csv(table: Table, path: str) -> None:
    """The same table as CSV (full precision, empty cells for missing values)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(table.columns)
        for row in table.rows:
            w.writerow(["" if v is None or (isinstance(v, float) and math.isnan(v)) else v
                        for v in row])


def _index(records: Iterable[Mapping]) -> dict:
    return {(r["scene"], r["method"]): r for r in records}


def _ok(rec: Mapping | None) -> bool:
    return rec is not None and rec.get("status") == "ok"


def _get(rec: Mapping | None, *path):
    if not _ok(rec):
        return None
    cur = rec
    for p in path:
        if not isinstance(cur, Mapping) or p not in cur:
            return None
        cur = cur[p]
    return cur


def _failures(records: Iterable[Mapping], scenes, methods) -> list[str]:
    idx = _index(records)
    out = []
    for s in scenes:
        for m in methods:
            r = idx.get((s, m))
            if r is None:
                out.append(f"{s} / {m}: not run")
            elif not _ok(r):
                out.append(f"{s} / {m}: {r.get('status', 'unknown status')}")
    return out


def _scene_columns(scenes: Sequence[str], metrics: Sequence[str]) -> list[str]:
    return ["Method"] + [f"{s} {m}" for s in scenes for m in metrics]


def table_nvs(records: Sequence[Mapping], scenes: Sequence[str],
              methods: Sequence[str] = BASELINES, which: str = "test") -> Table:
    """Paper Table 1 layout: PSNR / SSIM / LPIPS / Time per scene, one row per method.

    ``which``: ``"test"`` (held-out timesteps, all cameras) or ``"novel"``
    (off-trajectory / wide-FOV views).
    """
    what = {"test": "held-out test views", "novel": "off-trajectory and wide-FOV views"}[which]
    name = {"test": "table1_nvs", "novel": "table1b_novel_views"}[which]
    t = Table(name, f"Table 1{'b' if which == 'novel' else ''}: novel view synthesis "
              f"({what}) and reconstruction time",
              _scene_columns(scenes, ("PSNR↑", "SSIM↑", "LPIPS↓", "Time↓")))
    idx = _index(records)
    for m in methods:
        row = [METHOD_LABELS.get(m, m)]
        for s in scenes:
            r = idx.get((s, m))
            row += [_get(r, which, "psnr"), _get(r, which, "ssim"), _get(r, which, "lpips"),
                    _get(r, "seconds")]
            cov = _get(r, "coverage", which)
            if cov and cov[0] < cov[1]:
                t.notes.append(f"partial: {s} / {m} scored {cov[0]} of {cov[1]} views (the rest "
                               "had no pose: tracking lost)")
        t.rows.append(row)
    compiled = [f"{s} / {m} {idx[(s, m)]['compile_s']:.0f} s" for m in methods for s in scenes
                if isinstance((idx.get((s, m)) or {}).get("compile_s"), (int, float))]
    if compiled:
        t.notes.append("Time includes JAX compilation, shared by runs of the same shapes "
                       "through the persistent cache in run order (a later run loads what an "
                       "earlier one compiled); XLA compile seconds, all threads: "
                       + ", ".join(compiled))
    t.notes += [f"not available: {x}" for x in _failures(records, scenes, methods)]
    return t


def table_poses(records: Sequence[Mapping], scenes: Sequence[str],
                methods: Sequence[str] = ("mono", "sequential", "full", "pycolmap")) -> Table:
    """Paper Table 2 layout: RPE_t, RPE_r, ATE of the central camera, per scene."""
    t = Table("table2_poses", "Table 2: pose estimation (central camera, Sim(3)-aligned to GT; "
              "RPE_t and ATE in metres, RPE_r in degrees)",
              _scene_columns(scenes, ("RPE_t↓", "RPE_r↓", "ATE↓")))
    idx = _index(records)
    for m in methods:
        row = [METHOD_LABELS.get(m, m)]
        for s in scenes:
            r = idx.get((s, m))
            row += [_get(r, "pose", "rpe_t"), _get(r, "pose", "rpe_r"), _get(r, "pose", "ate")]
        t.rows.append(row)
    t.notes += [f"not available: {x}" for x in _failures(records, scenes, methods)]
    return t


def table_timing(records: Sequence[Mapping], scenes: Sequence[str], method: str = "full",
                 stages: Sequence[str] = tuple(STAGE_LABELS)) -> Table:
    """Paper Table 3 layout: per-module ms per keyframe (all K cameras) and per camera."""
    t = Table("table3_timing", f"Table 3: per-keyframe runtime breakdown ({METHOD_LABELS[method]})",
              ["Module"] + [f"{s} {c}" for s in scenes for c in ("ms/keyframe", "ms/camera-kf")])
    idx = _index(records)
    totals = {s: 0.0 for s in scenes}
    for st in stages:
        row = [STAGE_LABELS.get(st, st)]
        for s in scenes:
            r = idx.get((s, method))
            v = _get(r, "stage_ms", st)
            k = _get(r, "cameras")
            row += [v, None if v is None or not k else v / k]
            if v is not None:
                totals[s] += v
        t.rows.append(row)
    row = ["Per keyframe (total)"]
    for s in scenes:
        r = idx.get((s, method))
        k = _get(r, "cameras")
        row += [totals[s] if _ok(r) else None, totals[s] / k if _ok(r) and k else None]
    t.rows.append(row)
    t.notes += [f"not available: {x}" for x in _failures(records, scenes, [method])]
    return t


def table_ablations(records: Sequence[Mapping], scenes: Sequence[str],
                    methods: Sequence[str] = ABLATIONS) -> Table:
    """Paper Table 4 layout: PSNR / SSIM / LPIPS (held-out views) per ablation, plus ATE."""
    t = Table("table4_ablations", "Table 4: ablations (held-out test views; ATE in metres)",
              _scene_columns(scenes, ("PSNR↑", "SSIM↑", "LPIPS↓", "ATE↓")))
    idx = _index(records)
    for m in methods:
        row = [METHOD_LABELS.get(m, m)]
        for s in scenes:
            r = idx.get((s, m))
            row += [_get(r, "test", "psnr"), _get(r, "test", "ssim"), _get(r, "test", "lpips"),
                    _get(r, "pose", "ate")]
        t.rows.append(row)
    t.notes += [f"not available: {x}" for x in _failures(records, scenes, methods)]
    t.notes += _replay_notes(records, scenes, methods)
    return t


def _replay_notes(records: Sequence[Mapping], scenes: Sequence[str],
                  methods: Sequence[str]) -> list[str]:
    """What was reused: the runs that replayed the full run's recorded pose stream."""
    idx = _index(records)
    runs = [f"{s} / {m}" for s in scenes for m in methods
            if _get(idx.get((s, m)), "pose_stream") == "replay"]
    if not runs:
        return []
    return ["reused: " + ", ".join(runs) + " replayed the full run's recorded bootstrap and "
            "tracking (the tracker reads only images and its own state, never the Gaussians, "
            "so these switches cannot change it); their poses are full's, their times include "
            "full's recorded tracking time, and their peak RSS excludes the tracker's."]


def table_memory(records: Sequence[Mapping], scenes: Sequence[str]) -> Table:
    """Paper Table 5 layout: average / peak Gaussians and memory, w/o vs with merging."""
    t = Table("table5_memory", "Table 5: impact of Gaussian merging (peak process RSS in MB)",
              _scene_columns(scenes, ("AVG GS↓", "Peak GS↓", "Memory MB↓")))
    idx = _index(records)
    for m, label in (("no_merging", "w/o Merging"), ("full", "w Merging")):
        row = [label]
        for s in scenes:
            r = idx.get((s, m))
            row += [_get(r, "gaussians", "avg"), _get(r, "gaussians", "peak"),
                    _get(r, "memory_mb", "peak_rss")]
        t.rows.append(row)
    t.notes += [f"not available: {x}" for x in _failures(records, scenes, ("no_merging", "full"))]
    t.notes += _replay_notes(records, scenes, ("no_merging",))
    return t


def write_tables(records: Sequence[Mapping], out_dir: str,
                 scenes: Sequence[str] | None = None) -> dict[str, str]:
    """Write all tables as ``<name>.md`` / ``<name>.csv`` plus ``tables.md`` (all of them).

    Returns ``{table name: markdown text}``.
    """
    if scenes is None:
        scenes = list(dict.fromkeys(r["scene"] for r in records))
    os.makedirs(out_dir, exist_ok=True)
    tables = [table_nvs(records, scenes, which="test"), table_nvs(records, scenes, which="novel"),
              table_poses(records, scenes), table_timing(records, scenes),
              table_ablations(records, scenes), table_memory(records, scenes)]
    out = {}
    for tab in tables:
        md = to_markdown(tab)
        out[tab.name] = md
        with open(os.path.join(out_dir, f"{tab.name}.md"), "w") as f:
            f.write(md)
        to_csv(tab, os.path.join(out_dir, f"{tab.name}.csv"))
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write("\n".join(out.values()))
    return out


# ---------------------------------------------------------------------------- plots


def _series_plot(path: str, title: str, xlabel: str, ylabel: str,
                 lines: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                 equal_aspect: bool = False, styles: Mapping[str, str] | None = None) -> None:
    """One PNG line plot; matplotlib (Agg) when importable, else a plain OpenCV drawing."""
    styles = dict(styles or {})
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _cv2_plot(path, title, lines)
        return
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    for label, (x, y) in lines.items():
        if len(x):
            ax.plot(x, y, styles.get(label, "-"), label=label, linewidth=1.2, markersize=3)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if equal_aspect:
        ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    if lines:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _cv2_plot(path: str, title: str,
              lines: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> None:
    import cv2

    w, h, pad = 640, 480, 40
    img = np.full((h, w, 3), 255, np.uint8)
    pts = [np.asarray(list(zip(x, y, strict=True)), np.float64) for x, y in lines.values()
           if len(x)]
    cv2.putText(img, title[:70], (pad, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.rectangle(img, (pad, pad), (w - pad, h - pad), (0, 0, 0), 1)
    if pts:
        allp = np.concatenate(pts)
        lo, hi = allp.min(0), allp.max(0)
        span = np.where(hi - lo > 0, hi - lo, 1.0)
        colours = [(200, 60, 30), (30, 120, 220), (40, 170, 40), (150, 40, 160), (0, 0, 0)]
        for i, (label, p) in enumerate(zip(lines, pts, strict=False)):
            q = (p - lo) / span
            px = np.stack([pad + q[:, 0] * (w - 2 * pad), h - pad - q[:, 1] * (h - 2 * pad)], -1)
            col = colours[i % len(colours)]
            cv2.polylines(img, [px.astype(np.int32)], False, col, 1)
            cv2.putText(img, label[:40], (pad + 5, pad + 15 + 15 * i), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, col, 1)
    if not cv2.imwrite(path, img):
        raise OSError(f"could not write plot {path}")


def write_plots(records: Sequence[Mapping], out_dir: str,
                scenes: Sequence[str] | None = None) -> list[str]:
    """Per scene: trajectories vs GT (top view, all cameras), PSNR per keyframe and
    Gaussian count over time for every method with data. Returns the PNG paths."""
    if scenes is None:
        scenes = list(dict.fromkeys(r["scene"] for r in records))
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for s in scenes:
        recs = [r for r in records if r["scene"] == s and _ok(r)]
        tag = s.replace(":", "_")
        traj_lines, styles = {}, {}
        gt_done = False
        for r in recs:
            tr = r.get("trajectory") or {}
            if not gt_done and tr.get("gt"):
                for cam, p in tr["gt"].items():
                    p = np.asarray(p, np.float64).reshape(-1, 3)
                    traj_lines[f"GT {cam}"] = (p[:, 0], p[:, 1])
                    styles[f"GT {cam}"] = "k--"
                gt_done = True
            for cam, p in (tr.get("est") or {}).items():
                p = np.asarray(p, np.float64).reshape(-1, 3)
                traj_lines[f"{r['method']} {cam}"] = (p[:, 0], p[:, 1])
                styles[f"{r['method']} {cam}"] = ".-"
        path = os.path.join(out_dir, f"{tag}_trajectories.png")
        _series_plot(path, f"{s}: camera trajectories, top view (aligned to GT)", "x (m)",
                     "y (m)", traj_lines, equal_aspect=True, styles=styles)
        paths.append(path)
        for key, ylabel, fname in (("psnr", "training PSNR at the keyframe (dB)", "psnr"),
                                   ("gaussians", "live Gaussians", "gaussians")):
            lines = {}
            for r in recs:
                ser = r.get("series") or {}
                x, y = ser.get("timestep") or [], ser.get(key) or []
                pairs = [(a, b) for a, b in zip(x, y, strict=False) if b is not None]
                if pairs:
                    lines[r["method"]] = ([a for a, _ in pairs], [b for _, b in pairs])
            path = os.path.join(out_dir, f"{tag}_{fname}.png")
            _series_plot(path, f"{s}: {ylabel} per keyframe", "timestep", ylabel, lines,
                         styles={k: ".-" for k in lines})
            paths.append(path)
    return paths


# ------------------------------------------------------------------- running methods

PROTOCOL = (
    "Every test_every-th timestep (offset test_offset) is held out for all cameras and never "
    "updates Gaussians; held-out poses come from tracking (pose_source=track) or GT "
    "(pose_source=gt) and are NOT refined against their own image. Test views: held-out "
    "timesteps x all K cameras at full resolution (mono renders the non-central cameras with "
    "the GT rig transforms scaled into its world and the GT intrinsics; sequential uses its "
    "own per-image poses and its one camera model). Novel views: yaw/lateral/wide-FOV cameras "
    "attached to each method's own central pose at the held-out timesteps, offsets scaled by "
    "the Sim(3) scale of its central trajectory. Poses: central camera, Sim(3)-aligned to GT "
    "(evo definitions). LPIPS: AlexNet v0.1 unless stated."
)


@dataclass(frozen=True)
class RunSettings:
    """Typed settings of one method run (the experiment builds them from its flags).

    Attributes:
      pose_source: ``"track"`` or ``"gt"`` (see `jaxrig.pipeline.PipelineConfig`).
      test_every, test_offset: the hold rule.
      iters_per_keyframe: optimisation steps per keyframe.
      views: names of the novel views to score (those present under ``gt/novel``).
      lpips_net: ``"alex"`` / ``"vgg"`` / None.
      seed: pipeline seed.
    """

    pose_source: str = "track"
    test_every: int = 8
    test_offset: int = 4
    iters_per_keyframe: int = 10
    views: tuple[str, ...] = ()
    lpips_net: str | None = "alex"
    seed: int = 0


def _pipeline_config(method: str, s: RunSettings, test_every: int, base=None):
    """``base`` (a `jaxrig.pipeline.PipelineConfig`; None: its defaults) with the run
    settings and ``method``'s switch applied."""
    from jaxrig import pipeline as pl

    cfg = dataclasses.replace(base if base is not None else pl.PipelineConfig(),
                              pose_source=s.pose_source, test_every=test_every,
                              test_offset=s.test_offset,
                              iters_per_keyframe=s.iters_per_keyframe, seed=s.seed)
    if method == "no_merging":
        cfg = dataclasses.replace(cfg, insert=dataclasses.replace(cfg.insert, merge=False))
    elif method == "no_scheduling":
        cfg = dataclasses.replace(cfg, scheduler=dataclasses.replace(cfg.scheduler,
                                                                     scheduling=False))
    elif method == "no_camera_align":
        cfg = dataclasses.replace(cfg, align_cameras=False)
    elif method == "single_ba":
        from jaxrig import tracking

        base = cfg.track if cfg.track is not None else tracking.TrackConfig()
        cfg = dataclasses.replace(cfg, track=dataclasses.replace(base, single_ba=True))
    return cfg


def _se3_from_mat(m: np.ndarray) -> np.ndarray:
    import jax.numpy as jnp
    import jaxlie

    return np.asarray(jaxlie.SE3.from_matrix(jnp.asarray(m, jnp.float32)).wxyz_xyz)


def _mat_from_se3(p7) -> np.ndarray:
    import jax.numpy as jnp
    import jaxlie

    return np.asarray(jaxlie.SE3(jnp.asarray(p7, jnp.float32)).as_matrix(), np.float64)


#: Ablations whose tracking is exactly the full method's: they switch only mapping
#: (scheduling, merging, the optimisation's initial ``cam_from_central``), and the tracker
#: reads images and its own state, never the Gaussians. They may replay full's recorded
#: pose stream (`pose_stream`) instead of tracking again.
SAME_TRACKING = ("no_scheduling", "no_merging", "no_camera_align")


class _Replayed:
    """Stands in for the tracking state while a recorded pose stream is replayed."""

    def __deepcopy__(self, memo):
        return self


@contextlib.contextmanager
def pose_stream(path: str, mode: str, key: str, tracker=None):
    """Record, or replay, everything the tracker gives a `jaxrig.pipeline.Pipeline`.

    Yields a `jaxrig.pipeline.Tracker` to give the pipeline (``Pipeline(...,
    tracker=...)`` or its ``tracker`` attribute) for the run, and a dict ``info`` (its
    ``ms``: bootstrap, init_tracking, track — recorded wall ms), as ``(tracker, info)``.

    ``mode="record"``: the calls go to ``tracker`` (default: the method's own,
    `jaxrig.pipeline.Tracker()`); the bootstrap results (in call order) and every track
    output (by timestep) are pickled to ``path`` on a clean exit of the block, with the
    wall milliseconds they took. ``mode="replay"``: the yielded tracker returns exactly
    those results without running the bootstrap or the tracker (the tracking state is
    a placeholder). ``key`` names what the stream depends on (scene, settings,
    bootstrap and tracking configs); a stream recorded under another key, or a call
    sequence that does not match it, raises ``ValueError``.
    """
    import pickle

    from jaxrig import pipeline as pl

    base = pl.Tracker() if tracker is None else tracker
    if mode == "record":
        rec = {"key": key, "boot": [], "track": {},
               "ms": {"bootstrap": 0.0, "init_tracking": 0.0, "track": 0.0}}

        def timed(name, fn):
            def call(*a, **kw):
                t0 = time.perf_counter()
                out = fn(*a, **kw)
                rec["ms"][name] += 1e3 * (time.perf_counter() - t0)
                return out
            return call

        boot_fn, init_fn = timed("bootstrap", base.bootstrap), timed("init_tracking",
                                                                     base.init_tracking)
        track_timed = timed("track", base.track)

        def boot(*a, **kw):
            out = boot_fn(*a, **kw)
            rec["boot"].append(out)
            return out

        def track_call(track_state, images, t, config):
            state, out = track_timed(track_state, images, t, config)
            rec["track"][int(t)] = out
            return state, out
    elif mode == "replay":
        with open(path, "rb") as f:
            rec = pickle.load(f)
        if rec.get("key") != key:
            raise ValueError(f"pose stream {path}: recorded for another run ({rec.get('key')!r})")
        boots = list(rec["boot"])

        def boot(*a, **kw):
            if not boots:
                raise ValueError(f"pose stream {path}: more bootstrap calls than recorded")
            return boots.pop(0)

        def init_fn(*a, **kw):
            return _Replayed()

        def track_call(track_state, images, t, config):
            if int(t) not in rec["track"]:
                raise ValueError(f"pose stream {path}: timestep {t} was not tracked")
            return track_state, rec["track"][int(t)]
    else:
        raise ValueError(f"pose_stream: mode must be 'record' or 'replay', got {mode!r}")
    info = {"ms": rec["ms"]}
    yield pl.Tracker(bootstrap=boot, init_tracking=init_fn, track=track_call), info
    if mode == "record":
        tmp = f"{path}.partial"
        try:
            with open(tmp, "wb") as f:
                pickle.dump(rec, f)
            os.replace(tmp, path)
        except Exception as e:  # noqa: BLE001 - the run stands; its ablations track again
            import warnings

            warnings.warn(f"pose stream not saved ({type(e).__name__}: {e})", stacklevel=3)
            if os.path.exists(tmp):
                os.remove(tmp)


def run_method(scene_path: str, scene: str, method: str, s: RunSettings,
               stream: str = "", base=None) -> dict:
    """Reconstruct ``scene_path`` with ``method`` and score it: one run record (see top).

    ``base``: the `jaxrig.pipeline.PipelineConfig` every method starts from (None: the
    dataclass defaults; ``experiments/paper_tables.py`` passes the default experiment
    config, so ``full`` is what ``experiments.reconstruct`` runs); ``s`` then sets the
    pose source, hold rule, steps per keyframe and seed, and ``method`` its one switch.
    ``method``: ``full``, ``mono``, ``sequential`` or an ablation (`ABLATIONS`);
    ``no_camera_align`` starts every camera at the central camera's pose (identity
    ``cam_from_central``: no alignment, the joint optimisation has to find the rig).
    ``stream``: a pose-stream file (`pose_stream`): ``full`` records its tracking there,
    the `SAME_TRACKING` ablations replay it when it exists (their ``seconds`` then add
    the recorded tracking time, so times stay comparable); other methods ignore it.
    Raises whatever the pipeline raises (callers record it).
    """
    import json as _json

    import jax

    from jaxrig import pipeline as pl
    from jaxrig.io import open_scene, read_ground_truth
    from jaxrig.io.scene import RigFrame, SceneGroundTruth
    from jaxrig.io.tum import TumTrajectory

    sc = open_scene(scene_path)
    names = tuple(sc.names)
    k_all = len(names)
    gt = read_ground_truth(scene_path, cameras=names)
    with open(os.path.join(scene_path, "gt", "rig.json")) as f:
        central_name = _json.load(f)["central_camera"]
    c = names.index(central_name)
    size = sc.image_sizes[c]
    num_t = len(sc)
    gt_mats = {n: gt.trajectories[n].matrices() for n in names}
    _, test_ts = split_timesteps(num_t, s.test_every, s.test_offset)

    if method == "mono":
        p_names, p_gt = (central_name,), read_ground_truth(scene_path, cameras=[central_name])
        cfg = _pipeline_config(method, s, s.test_every, base)
        frames = (RigFrame(f.index, f.timestamps[c:c + 1], [f.images[c]], p_names) for f in sc)
        index_of = {(t, c): (t, 0) for t in range(num_t)}
    elif method == "sequential":
        p_names = ("seq",)
        seq_pose = np.stack([gt_mats[names[k]][t] for t in range(num_t) for k in range(k_all)])
        fps_ts = np.arange(num_t * k_all, dtype=np.float64) / k_all
        p_gt = SceneGroundTruth(gt.root, {"seq": gt.intrinsics[central_name]}, {"seq": size},
                                {"seq": TumTrajectory.from_matrices(fps_ts, seq_pose)})
        cfg = _pipeline_config(method, s, 0, base)  # holds are by rig timestep: set below
        frames = (RigFrame(f.index * k_all + k, f.timestamps[k:k + 1], [f.images[k]], p_names)
                  for f in sc for k in range(k_all))
        index_of = {(t, k): (t * k_all + k, 0) for t in range(num_t) for k in range(k_all)}
    else:
        p_names, p_gt = names, gt
        cfg = _pipeline_config(method, s, s.test_every, base)
        frames = iter(sc)
        index_of = {(t, k): (t, k) for t in range(num_t) for k in range(k_all)}
    p = pl.Pipeline(cfg, p_names, [size] * len(p_names), p_gt)
    if method == "sequential":
        p.is_test = lambda i: is_held_out(int(i) // k_all, s.test_every, s.test_offset)

    mode = ""
    if not stream or s.pose_source != "track":
        pass
    elif method == "full":
        mode = "record"
    elif method in SAME_TRACKING and os.path.isfile(stream):
        mode = "replay"
    key = _json.dumps([scene, os.path.basename(os.path.normpath(scene_path)),
                       dataclasses.asdict(s), repr(cfg.bootstrap), repr(cfg.track)], default=str)
    start = time.perf_counter()
    if mode:
        with pose_stream(stream, mode, key) as (tracker, info):
            p.tracker = tracker
            pl.run_stream(p, frames)
    else:
        pl.run_stream(p, frames)
    seconds = time.perf_counter() - start
    replayed_s = sum(info["ms"].values()) / 1e3 if mode == "replay" else 0.0
    seconds += replayed_s

    # ---- poses: {(t, k): cam_from_world [4, 4]} in the estimate's world
    cams = p.camera_poses()
    est_pose = {}
    for (t, k), (i, kk) in index_of.items():
        if i in cams:
            est_pose[(t, k)] = _mat_from_se3(cams[i][kk])
    central_est = {t: np.linalg.inv(est_pose[(t, c)]) for t in range(num_t) if (t, c) in est_pose}
    pose = pose_metrics(central_est, gt_mats[central_name])
    ts = sorted(central_est)
    r, tr, sc3 = align_sim3(np.stack([central_est[t][:3, 3] for t in ts]),
                            gt_mats[central_name][ts, :3, 3]) if ts else (np.eye(3), 0.0, 1.0)
    per_metre = 1.0 / sc3 if sc3 > 0 else 1.0

    # ---- the views to score
    intr_est = np.asarray(p.state.optim.keyframes.intrinsics, np.float64)
    k_model = intr_est.shape[0]
    w, h = size
    # exact, with a tight (tile, Gaussian) capacity; antialiased as the model was trained
    render = pl.ViewRenderer(w, h, antialiased=p.state.optim.config.antialiased)
    score = make_image_metrics(s.lpips_net)
    g = p.state.gaussians()

    def view(pose_cfw: np.ndarray, intr: np.ndarray) -> np.ndarray:
        out = render(g, _se3_from_mat(pose_cfw)[None], np.asarray(intr, np.float32)[None])
        return np.asarray(out[0])

    test_rows = []
    for t in test_ts:
        imgs = None
        for k in range(k_all):
            if method == "mono" and k != c:
                if (t, c) not in est_pose:
                    continue
                c_from_k = np.linalg.inv(gt_mats[names[c]][t]) @ gt_mats[names[k]][t]
                c_from_k[:3, 3] *= per_metre
                pose_k, intr_k = np.linalg.inv(c_from_k) @ est_pose[(t, c)], gt.intrinsics[
                    names[k]]
            elif (t, k) in est_pose:
                pose_k = est_pose[(t, k)]
                intr_k = intr_est[index_of[(t, k)][1] if k_model > 1 else 0]
            else:
                continue
            if imgs is None:
                imgs = _frame_images(scene_path, t)
            test_rows.append({"timestep": t, "camera": names[k],
                              **score(view(pose_k, intr_k), imgs[k])})
    novel_rows, novel_expected = [], []
    if s.views:
        from jaxrig.io.synthetic.novel_views import novel_intrinsics, read_novel_views

        nvs = read_novel_views(scene_path)
        c_intr = intr_est[index_of[(0, c)][1] if k_model > 1 else 0]
        for v in nvs.views:
            if v.name not in s.views:
                continue
            for f in nvs.frames:
                novel_expected.append((v.name, f))
                if (f, c) not in est_pose:
                    continue
                pose_v = novel_view_pose(est_pose[(f, c)], nvs.central_from_view[v.name],
                                         per_metre)
                novel_rows.append({"view": v.name, "timestep": f, **score(
                    view(pose_v, novel_intrinsics(c_intr, v)), nvs.image(v.name, f))})

    # ---- trajectories (aligned) for the plot, Gaussians, timing
    traj = {"gt": {}, "est": {}}
    for k in range(k_all):
        tk = [t for t in range(num_t) if (t, k) in est_pose]
        if not tk or (method == "mono" and k != c):
            continue
        centres = np.stack([np.linalg.inv(est_pose[(t, k)])[:3, 3] for t in tk])
        traj["est"][names[k]] = np.round(apply_sim3(centres, r, tr, sc3), 4).tolist()
        traj["gt"][names[k]] = np.round(gt_mats[names[k]][tk, :3, 3], 4).tolist()
    log = p.log
    counts = [row["gaussians"] for row in log if "gaussians" in row]
    nkf = max(len(log), 1)
    state_bytes = sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(p.state)
                      if hasattr(x, "nbytes"))
    by_view = {}
    for name in dict.fromkeys(r_["view"] for r_ in novel_rows):
        by_view[name] = mean_metrics(r_ for r_ in novel_rows if r_["view"] == name)
    return {
        "scene": scene, "method": method, "status": "ok", "seconds": round(seconds, 2),
        "cameras": len(p_names) if method != "sequential" else 1,
        "streams": k_all, "keyframes": p.num_keyframes, "timesteps": num_t,
        "test": mean_metrics(test_rows), "novel": mean_metrics(novel_rows),
        "novel_by_view": by_view, "pose": pose,
        "coverage": {"test": [len(test_rows), len(test_ts) * k_all],
                     "novel": [len(novel_rows), len(novel_expected)]},
        "stage_ms": {k_: v / nkf for k_, v in p.stage_ms.items()},
        "gaussians": {"avg": float(np.mean(counts)) if counts else None,
                      "peak": int(max(counts)) if counts else None,
                      "final": int(p.num_gaussians)},
        "memory_mb": {"state": round(state_bytes / 2**20, 1)},
        "series": {"timestep": [row["timestep"] / k_all if method == "sequential"
                                else row["timestep"] for row in log],  # rig timesteps
                   "psnr": [row.get("psnr_last_step") for row in log],
                   "gaussians": [row.get("gaussians") for row in log]},
        "trajectory": traj, "test_rows": test_rows, "novel_rows": novel_rows,
        "notes": f"pose_source={s.pose_source}; lost timesteps: "
                 f"{sorted(set(range(num_t)) - set(central_est))}"
                 + (f"; bootstrap and tracking replayed from the full run's recorded pose "
                    f"stream ({replayed_s:.1f} s recorded, included in seconds)"
                    if mode == "replay" else ""),
        "pose_stream": mode or None,
        "bootstrap_s": round(p.bootstrap_ms / 1e3, 2),
    }


def _frame_images(scene_path: str, t: int) -> list[np.ndarray]:
    """The K uint8 images ``[H, W, 3]`` of timestep ``t`` of the scene folder."""
    from jaxrig.io import open_scene

    for fr in open_scene(scene_path, start=t, max_frames=1):
        return [np.asarray(im) for im in fr.images]
    raise ValueError(f"{scene_path}: timestep {t} cannot be read")
