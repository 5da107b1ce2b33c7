"""The paper's comparative evidence (Tables 1-5, trajectory / PSNR / Gaussian plots) on any scene.

    python -m experiments.paper_tables --scenes street:front3,street:helmet5,aerial:drone2 \
        --out DIR [--quick] [--methods full,mono,...] [--pose_source track|gt] [--no_colmap]

Every method starts from one pipeline config, ``configs/<--base_config>.py`` (default:
what ``experiments.reconstruct`` runs; `_base_config`), at the run's frame size. For
every scene (built-in synthetic ``scene:rig``, generated once into the cache) it
writes off-trajectory / wide-FOV GT views (`jaxrig.io.synthetic.novel_views`) at the
held-out timesteps, then runs each method through the same pipeline, one subprocess per
run (peak memory per run; a crash or timeout costs only that cell; its output in
DIR/logs/), ``--jobs`` of them at a time (quick: 2; a cold JAX compile is mostly one
thread, so two runs share the 2 cores; their times then include that contention). All
runs share one persistent JAX compilation cache (``JAXRIG_COMPILATION_CACHE``, default
~/.cache/jaxrig/jax; every compile is written, however short), so a later run of the
same shapes loads instead of compiling. The ablations that cannot change tracking
(`jaxrig.evaluation.SAME_TRACKING`) replay the full run's recorded bootstrap + tracking
(DIR/pose_streams/, `jaxrig.evaluation.pose_stream`) instead of tracking again; the
tables' notes say which runs did:

* ``full``: the rig method. ``mono``: the central camera's stream only. ``sequential``:
  all streams flattened into one temporal sequence (t0 cam0, t0 cam1, ..., t1 cam0, ...),
  one camera model, no rig (as the paper runs the monocular peers).
* ablations ``single_ba`` (tracker without the rig constraint), ``no_camera_align``
  (every camera starts at the central camera's pose: no alignment), ``no_scheduling``
  (uniform keyframe sampling, fixed LOD schedule), ``no_merging`` (no inter-camera merge).
* ``pycolmap``: COLMAP incremental SfM on all images (offline peer, Table 2 only).

Evaluation protocol (stated in the tables' notes and DIR/records.json): every
``test_every``-th timestep is held out for all cameras; held-out poses come from
tracking, never refined against their own image. Views every method is scored on: the
held-out timesteps x all K cameras (``mono`` renders the non-central cameras with the
GT rig transforms scaled into its world, ``sequential`` with its own per-image poses),
and the novel views attached to each method's own central pose. Poses: central camera,
Sim(3)-aligned to GT. Writes DIR/records.json, DIR/tables.md (+ one .md/.csv per
table), DIR/plots/*.png, and prints one JSON line per table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

_SCENES = flags.DEFINE_string("scenes", "street:front3,street:helmet5,aerial:drone2",
                              "comma-separated scene:rig of the built-in synthetic scenes")
_OUT = flags.DEFINE_string("out", "", "output folder (tables, plots, records)")
_QUICK = flags.DEFINE_bool("quick", False, "small frames and few timesteps (15 min budget)")
_METHODS = flags.DEFINE_string("methods", "full,mono,sequential,single_ba,no_camera_align,"
                               "no_scheduling,no_merging", "methods to run")
_POSE = flags.DEFINE_enum("pose_source", "track", ["track", "gt"], "pipeline pose source")
_COLMAP = flags.DEFINE_bool("colmap", True, "run pycolmap for Table 2")
_FRAMES = flags.DEFINE_integer("frames", 0, "timesteps per scene (0: 40, quick 24)")
_SIZE = flags.DEFINE_string("size", "", "WxH (default 320x240, quick 160x120)")
_TIMEOUT = flags.DEFINE_integer("run_timeout", 0, "seconds per run (0: 1800; quick: only the "
                                "budget left, so one slow cold run is not cut off)")
_CACHE = flags.DEFINE_string("cache_dir", "~/.cache/jaxrig/scenes", "synthetic scene cache")
_BUDGET = flags.DEFINE_integer("budget_s", -1, "total seconds for all runs; runs that no longer "
                               "fit are recorded as skipped (-1: none, quick 870)")
_REUSE = flags.DEFINE_string("reuse", "", "records.json of an earlier run: its ok records with "
                              "the same settings are kept instead of rerun (resume)")
_JOBS = flags.DEFINE_integer("jobs", 0, "runs at a time (0: 2 with --quick, else 1). A cold "
                             "compile is mostly one thread, so two runs share 2 cores well; "
                             "their times then include that contention")
_CONFIG = flags.DEFINE_string("base_config", "default", "module under configs/ every method "
                               "starts from (the pipeline settings of experiments.reconstruct)")
_WORKER = flags.DEFINE_string("worker", "", "internal: JSON spec of one run")
_MIN_RUN_S = 45  # a run is not started with less time than this left in the budget

_BOOTSTRAP_ERRORS = ("error: StreamEndedDuringBootstrap", "error: BootstrapError")

ALL_METHODS = ("full", "mono", "sequential", "single_ba", "no_camera_align", "no_scheduling",
               "no_merging")


@dataclasses.dataclass(frozen=True)
class Settings:
    frames: int = 40
    width: int = 320
    height: int = 240
    seed: int = 0
    pose_source: str = "track"
    test_every: int = 8
    test_offset: int = 4
    iters_per_keyframe: int = 10
    views: tuple[str, ...] = ()
    lpips_net: str = "alex"
    timeout_s: int = 1800  # <= 0: only the budget left bounds a run
    config: str = "default"  # configs/<config>.py: the pipeline every method starts from


def _settings(quick: bool) -> Settings:
    from jaxrig.io.synthetic.novel_views import DEFAULT_VIEWS

    s = Settings(pose_source=_POSE.value, views=tuple(v.name for v in DEFAULT_VIEWS),
                 config=_CONFIG.value)
    if quick:
        # 160x120: the calibration-free bootstrap needs >= 50 SIFT keypoints per camera
        # frame, which 96x72 street views do not give. 24 timesteps = the bootstrap's
        # largest window (the pipeline grows it from n_init = 8 up to 3 n_init before its
        # last try): with 12, every scene ended inside the bootstrap (front3 started only
        # at the end-of-stream try, so nothing was tracked and single_ba equalled full;
        # helmet5 never started), a property of the stream length, not of one scene.
        s = dataclasses.replace(s, frames=24, width=160, height=120, test_every=6, test_offset=3,
                                iters_per_keyframe=5, timeout_s=0,
                                views=("yaw-30", "yaw+15", "lat-1.0", "lat+0.5", "wide"))
    if _FRAMES.value:
        s = dataclasses.replace(s, frames=_FRAMES.value)
    if _SIZE.value:
        w, h = (int(x) for x in _SIZE.value.lower().split("x"))
        s = dataclasses.replace(s, width=w, height=h)
    if _TIMEOUT.value:
        s = dataclasses.replace(s, timeout_s=_TIMEOUT.value)
    return s


def _reusable(path: str, settings: Settings) -> dict:
    """``{(scene, method): record}`` of the ok records of an earlier run with equal settings."""
    if not path:
        return {}
    with open(os.path.expanduser(path)) as f:
        old = json.load(f)
    if old.get("meta", {}).get("settings") != json.loads(json.dumps(dataclasses.asdict(settings))):
        print(f"paper_tables: {path} has other settings; nothing reused", file=sys.stderr)
        return {}
    return {(r["scene"], r["method"]): r for r in old.get("records", [])
            if r.get("status") == "ok"}


def _run_order(scenes, methods, colmap: bool, quick: bool) -> list[tuple[str, str]]:
    """(scene, method) in the order they run. Quick: what matters most first (the first
    scene's full / mono / sequential, then full on the other scenes, then the first
    scene's ablations and COLMAP, then the rest), so a spent budget drops the least
    important cells."""
    extra = ["pycolmap"] if colmap else []
    if not quick:
        return [(s, m) for s in scenes for m in list(methods) + extra]
    base = [m for m in ("full", "mono", "sequential") if m in methods]
    rest = [m for m in methods if m not in base] + extra
    order = [(scenes[0], m) for m in base]
    order += [(s, "full") for s in scenes[1:] if "full" in methods]
    order += [(scenes[0], m) for m in rest]
    order += [(s, m) for s in scenes[1:] for m in base + rest if (s, m) not in order]
    return order


class _Run:
    """One run in a fresh process (started at once); `poll` gives its record when done.
    The run's stdout + stderr go to ``log_path`` (JAX_LOG_COMPILES=1 in the environment
    puts every compile and its time there)."""

    def __init__(self, spec: dict, timeout_s: float, log_path: str):
        fd, self.rec_path = tempfile.mkstemp(suffix=".json", prefix="jaxrig-run-")
        os.close(fd)
        spec = dict(spec, record=self.rec_path)
        cmd = [sys.executable, "-m", "experiments.paper_tables", f"--worker={json.dumps(spec)}"]
        self.base = {"scene": spec["scene"], "method": spec["method"]}
        self.timeout_s, self.log_path = timeout_s, log_path
        self.log = open(log_path, "w")  # noqa: SIM115 - closed in poll
        self.start = time.perf_counter()
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)

    def poll(self) -> dict | None:
        wall = time.perf_counter() - self.start
        timed_out = self.proc.poll() is None and wall > self.timeout_s
        if timed_out:
            self.proc.kill()
            self.proc.wait()
        elif self.proc.poll() is None:
            return None
        self.log.close()
        try:
            if timed_out:
                rec = {**self.base, "status": f"error: timed out after {self.timeout_s:.0f} s"}
            else:
                with open(self.rec_path) as f:
                    rec = json.load(f)
        except (OSError, ValueError):
            with open(self.log_path) as f:
                lines = f.read().strip().splitlines()
            tail = " ".join(lines[-3:])[-300:]
            rec = {**self.base, "status": f"error: exit {self.proc.returncode}: {tail}"}
        finally:
            if os.path.exists(self.rec_path):
                os.remove(self.rec_path)
        rec["process_seconds"] = round(wall, 1)
        return rec


def main(argv):
    del argv
    from experiments import common

    common.setup_jax()
    if _WORKER.value:
        spec = json.loads(_WORKER.value)
        # every compile into the shared persistent cache, however short: the next run
        # of the same shapes (another method, another process) loads instead of compiling
        import jax

        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        compile_s = [0.0]

        def on_duration(event: str, seconds: float, **_) -> None:
            if event == "/jax/core/compile/backend_compile_duration":
                compile_s[0] += seconds

        jax.monitoring.register_event_duration_secs_listener(on_duration)
        rec = _worker(spec)
        rec["compile_s"] = round(compile_s[0], 1)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        rec.setdefault("memory_mb", {})["peak_rss"] = round(ru.ru_maxrss / 1024.0, 1)
        rec["cpu_s"] = round(ru.ru_utime + ru.ru_stime, 1)
        with open(spec["record"], "w") as f:
            json.dump(rec, f)
        return 0
    from jaxrig import evaluation as ev

    if not _OUT.value:
        print("paper_tables: --out is required", file=sys.stderr)
        return 2
    out = os.path.abspath(os.path.expanduser(_OUT.value))
    os.makedirs(out, exist_ok=True)
    settings = _settings(_QUICK.value)
    scenes = [s.strip() for s in _SCENES.value.split(",") if s.strip()]
    methods = [m.strip() for m in _METHODS.value.split(",") if m.strip()]
    bad = [m for m in methods if m not in ALL_METHODS]
    if bad:
        print(f"paper_tables: unknown methods {bad}; valid: {ALL_METHODS}", file=sys.stderr)
        return 2
    budget = _BUDGET.value if _BUDGET.value >= 0 else (870 if _QUICK.value else 0)
    start = time.perf_counter()
    code_at_start = _git_describe()
    paths = {}
    reuse = _reusable(_REUSE.value, settings)
    for scene in scenes:  # a pose stream is only replayed from this invocation's full run
        stale = os.path.join(out, "pose_streams", scene.replace(":", "_") + ".pkl")
        if (scene, "full") not in reuse and os.path.exists(stale):
            os.remove(stale)
    order = _run_order(scenes, methods, _COLMAP.value, _QUICK.value)
    done: dict = {}
    running: dict = {}
    jobs = _JOBS.value if _JOBS.value > 0 else (2 if _QUICK.value else 1)
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    os.makedirs(os.path.join(out, "pose_streams"), exist_ok=True)
    for task in order:
        if task in reuse:
            done[task] = reuse[task]
    pending = [t for t in order if t not in done]

    def waits(task) -> bool:  # replays the scene's full run: start it once that has ended
        scene, m = task
        return (m in ev.SAME_TRACKING and (scene, "full") in order
                and (scene, "full") not in done)

    def save():
        """DIR/records.json of the runs done so far (after every run: a killed invocation
        can be resumed with --reuse)."""
        records = [done[t] for t in order if t in done]
        meta = {"settings": dataclasses.asdict(settings), "scenes": scenes, "methods": methods,
                "git": code_at_start if code_at_start == _git_describe() else
                f"{code_at_start} .. {_git_describe()} (the tree changed during the runs)",
                "quick": _QUICK.value, "jobs": jobs,
                "seconds": round(time.perf_counter() - start, 1), "protocol": ev.PROTOCOL}
        tmp = os.path.join(out, "records.json.partial")
        with open(tmp, "w") as f:
            json.dump({"meta": meta, "records": records}, f, indent=1, default=_json_default)
        os.replace(tmp, os.path.join(out, "records.json"))
        return records, meta

    while pending or running:
        for task in list(pending):
            if len(running) >= jobs:
                break
            if waits(task):
                continue
            pending.remove(task)
            scene, m = task
            # single_ba and the SAME_TRACKING ablations bootstrap exactly as full does
            # (same images, config, seed): when full's failed, theirs would too
            full_status = str(done.get((scene, "full"), {}).get("status", ""))
            same_bootstrap = m == "single_ba" or m in ev.SAME_TRACKING
            if same_bootstrap and full_status.startswith(_BOOTSTRAP_ERRORS):
                done[task] = {"scene": scene, "method": m, "status": (
                    f"skipped: its bootstrap is full's, which failed ({full_status})")}
                continue
            left = budget - (time.perf_counter() - start) if budget else math.inf
            if left < _MIN_RUN_S:
                done[task] = {"scene": scene, "method": m,
                              "status": f"skipped: time budget ({budget} s) spent"}
                continue
            if scene not in paths:
                try:
                    paths[scene] = _prepare_scene(scene, settings, _CACHE.value)
                except (ValueError, OSError) as e:
                    paths[scene] = e
            if isinstance(paths[scene], Exception):
                done[task] = {"scene": scene, "method": m,
                              "status": f"error: scene: {paths[scene]}"}
                continue
            left = budget - (time.perf_counter() - start) if budget else math.inf
            stem = scene.replace(":", "_")
            spec = {"scene": scene, "method": m, "path": paths[scene],
                    "settings": dataclasses.asdict(settings),
                    "stream": os.path.join(out, "pose_streams", f"{stem}.pkl")}
            running[task] = _Run(spec, min(settings.timeout_s, left) if settings.timeout_s > 0
                                 else left,
                                 os.path.join(out, "logs", f"{stem}_{m}.log"))
        for task, run in list(running.items()):
            rec = run.poll()
            if rec is None:
                continue
            del running[task]
            done[task] = rec
            save()
            print(json.dumps({"run": f"{task[0]}/{task[1]}", "status": rec.get("status"),
                              "seconds": rec.get("seconds"), "cpu_s": rec.get("cpu_s"),
                              "test_psnr": (rec.get("test") or {}).get("psnr"),
                              "elapsed_s": round(time.perf_counter() - start, 1),
                              "load": _loadavg()}), flush=True)
        time.sleep(0.5)
    records, meta = save()
    tables = ev.write_tables(records, out, scenes)
    with open(os.path.join(out, "tables.md"), "a") as f:
        f.write(f"\nProtocol: {ev.PROTOCOL}\n\nSettings: {json.dumps(meta['settings'])}; "
                f"code {meta['git']}; total wall time {meta['seconds']} s with {jobs} runs "
                f"at a time (their Time cells include that contention).\n")
    ev.write_plots(records, os.path.join(out, "plots"), scenes)
    for name, md in tables.items():
        print(json.dumps({"figure": name, "markdown": md}))
    print(json.dumps({"figure": "paper_tables", "out": out, "seconds": meta["seconds"]}))
    return 0


def _worker(spec: dict) -> dict:
    """Run one method (in this process) and return its record; errors become records."""
    import traceback

    from jaxrig import evaluation as ev

    st = spec["settings"]
    if spec["method"] == "pycolmap":
        return _colmap_record(spec["scene"], spec["path"], Settings(**{
            k: tuple(v) if isinstance(v, list) else v for k, v in st.items()}))
    base = _base_config(st)
    rs = ev.RunSettings(pose_source=st["pose_source"], test_every=st["test_every"],
                        test_offset=st["test_offset"],
                        iters_per_keyframe=st["iters_per_keyframe"], views=tuple(st["views"]),
                        lpips_net=st["lpips_net"], seed=st["seed"])
    try:
        try:
            return ev.run_method(spec["path"], spec["scene"], spec["method"], rs,
                                 stream=spec.get("stream", ""), base=base)
        except ValueError as e:  # a stale / mismatched pose stream: track again
            if "pose stream" not in str(e):
                raise
            print(f"paper_tables: {e}; tracking again", file=sys.stderr)
            return ev.run_method(spec["path"], spec["scene"], spec["method"], rs, base=base)
    except Exception as e:  # noqa: BLE001 - one failed cell must not stop the tables
        traceback.print_exc()
        msg = " ".join(str(e).split())[:300] or type(e).__name__
        return {"scene": spec["scene"], "method": spec["method"],
                "status": f"error: {type(e).__name__}: {msg}"}


def _base_config(st: dict):
    """The `jaxrig.pipeline.PipelineConfig` every method of a run starts from:
    ``configs/<config>.py`` (default: what ``experiments.reconstruct`` runs), its
    ablation switches off. Its starting (tile, Gaussian) pair bucket
    (``optim.max_intersections``) is stated for its own frame size and scales here with
    the pixel count (the pairs a view needs do; each growth is one more compile of the
    training step per LOD level, and the quick mode is mostly compiles). The Gaussian and
    visible-Gaussian buckets do not scale: they follow what is inserted, not the pixels.
    The bootstrap's focal-determinacy gate (``max_focal_std``, relative) is stated for the
    config's frame width too and scales with the pixel pitch: the same keypoint noise in
    pixels leaves a relative focal std ~ 1 / width (street/front3 at 8 frames: 0.23-0.60 %
    at 160x120 against <= 0.3 % at 320x240), so with the unscaled gate a 160x120 stream
    never starts tracking before its last bootstrap try."""
    import importlib

    from experiments import common
    from jaxrig import optimize as opt

    c = importlib.import_module(f"configs.{st.get('config', 'default')}").get_config()
    mi = int(c.optim.get("max_intersections", 0))
    area = (st["width"] * st["height"]) / float(c.data.width * c.data.height)
    if mi > 0 and area != 1.0:
        c.optim.max_intersections = opt.intersection_bucket(max(int(mi * area), 1), 1.0)
    pc = common.pipeline_config(c)
    gate = pc.bootstrap.max_focal_std
    if gate is not None and st["width"] != c.data.width:
        pc = dataclasses.replace(pc, bootstrap=dataclasses.replace(
            pc.bootstrap, max_focal_std=gate * c.data.width / st["width"]))
    return pc


def _prepare_scene(scene: str, s: Settings, cache_dir: str) -> str:
    """The cached synthetic scene ``name:rig`` plus its novel views at the held-out steps."""
    from jaxrig import evaluation as ev
    from jaxrig.io.builtin import ensure_synthetic_scene
    from jaxrig.io.synthetic.novel_views import DEFAULT_VIEWS, ensure_novel_views

    if scene.count(":") != 1:
        raise ValueError(f"scene {scene!r}: expected NAME:RIG, e.g. street:front3")
    name, rig = scene.split(":")
    path, _ = ensure_synthetic_scene(cache_dir, name, rig, s.frames, s.width, s.height, s.seed)
    _, test = ev.split_timesteps(s.frames, s.test_every, s.test_offset)
    views = [v for v in DEFAULT_VIEWS if v.name in s.views]
    if views and test:
        ensure_novel_views(path, test, views)
    return path


def _colmap_record(scene: str, path: str, s: Settings) -> dict:
    """pycolmap incremental SfM on all images of all cameras (one camera model per folder);
    the central camera's poses scored like the pipeline's (Table 2)."""
    from experiments import common
    from jaxrig import evaluation as ev
    from jaxrig.io import open_scene, read_ground_truth

    base = {"scene": scene, "method": "pycolmap"}
    try:
        import pycolmap
    except ImportError as e:
        return {**base, "status": f"error: pycolmap not installed ({e})"}
    sc = open_scene(path)
    names = tuple(sc.names)
    with open(os.path.join(path, "gt", "rig.json")) as f:
        central = json.load(f)["central_camera"]
    gt = read_ground_truth(path, cameras=[central])
    files = [f"{n}/{t:06d}.png" for n in names for t in range(len(sc))]
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="jaxrig-colmap-") as work:
        db = os.path.join(work, "database.db")
        try:
            # one thread and a fixed seed for extraction, matching and mapping: threaded,
            # the same images gave a different model every run (street/front3 quick: ATE
            # 0.056, 2.44, 0.059, 0.069, 0.086 m); single-threaded three runs agree
            # exactly and take 8-9 s instead of 10-15
            opts = common.colmap_options(1, s.seed)
            pycolmap.extract_features(db, path, image_names=files,
                                      camera_mode=pycolmap.CameraMode.PER_FOLDER,
                                      extraction_options=opts["extraction"])
            pycolmap.match_exhaustive(db, matching_options=opts["matching"])
            models = pycolmap.incremental_mapping(db, path, os.path.join(work, "sparse"),
                                                  options=opts["mapping"])
        except Exception as e:  # noqa: BLE001 - report, never abort the tables
            return {**base, "status": f"error: {type(e).__name__}: {e}"}
        seconds = time.perf_counter() - start
        if not models:
            return {**base, "status": "error: no model reconstructed", "seconds": seconds}
        model = max(models.values(), key=lambda m: m.num_reg_images())
        est = {}
        for iid in model.reg_image_ids():
            img = model.images[iid]
            if img.name.startswith(central + "/"):
                t = int(os.path.splitext(os.path.basename(img.name))[0])
                cfw = np.eye(4)
                cfw[:3, :] = np.asarray(img.cam_from_world().matrix())
                est[t] = np.linalg.inv(cfw)
        pose = ev.pose_metrics(est, gt.trajectories[central].matrices())
        return {**base, "status": "ok", "seconds": round(seconds, 2), "pose": pose,
                "notes": f"{model.num_reg_images()}/{len(files)} images registered in the "
                         f"largest of {len(models)} models; {len(est)} central poses"}


def _loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return ""


def _git_describe() -> str:
    """``HEAD`` commit (+ ``-dirty``): the code the records were made with."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    app.run(main)
