"""eval_traj end to end through a subprocess, against evo on the same files."""

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from jaxrig.io.tum import TumTrajectory, write_tum

pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "experiments.eval_traj", *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("traj")
    rng = np.random.default_rng(0)
    n = 30
    t = 0.1 * np.arange(n)
    pos = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0))
    write_tum(d / "gt.txt", TumTrajectory(t, pos, rot.as_quat()))
    # Estimate: noisy, in another frame at scale 2, jittered stamps, two rows missing.
    r0 = Rotation.from_rotvec([0.3, -0.2, 1.0])
    epos = 2.0 * r0.apply(pos + rng.normal(0, 0.02, pos.shape)) + [1.0, 2.0, 3.0]
    erot = r0 * Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))) * rot
    et = t + rng.uniform(-0.003, 0.003, n)
    keep = np.setdiff1d(np.arange(n), [4, 17])
    write_tum(d / "est.txt", TumTrajectory(et[keep], epos[keep], erot.as_quat()[keep]))
    return d


def _evo(d, correct_scale, delta):
    ref = file_interface.read_tum_trajectory_file(str(d / "gt.txt"))
    est = file_interface.read_tum_trajectory_file(str(d / "est.txt"))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=0.01)
    est = copy.deepcopy(est)
    est.align(ref, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=delta)
    rpe_t.process_data((ref, est))
    rpe_r = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, delta=delta)
    rpe_r.process_data((ref, est))
    rmse = evo_metrics.StatisticsType.rmse
    return ape.get_statistic(rmse), rpe_t.get_statistic(rmse), rpe_r.get_statistic(rmse)


def test_eval_traj_sim3_matches_evo(pair):
    p = _run(pair / "est.txt", pair / "gt.txt", "--align", "sim3", "--delta", "2")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    assert set(out) == {"n", "ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "scale"}
    assert out["n"] == 28
    ate, rt, rr = _evo(pair, True, 2)
    np.testing.assert_allclose(
        [out["ate_rmse"], out["rpe_trans_rmse"], out["rpe_rot_rmse_deg"]], [ate, rt, rr], rtol=1e-6
    )
    np.testing.assert_allclose(out["scale"], 0.5, rtol=0.02)


def test_eval_traj_none_and_tolerance(pair):
    p = _run(pair / "est.txt", pair / "gt.txt", "--align=none", "--t_max_diff=0.001")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["n"] < 28 and out["scale"] == 1.0


def _assert_one_line_error(p, *needles):
    assert p.returncode != 0
    assert p.stdout == ""
    err = p.stderr.strip().splitlines()
    assert len(err) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in err[0]


def test_eval_traj_missing_file(pair):
    _assert_one_line_error(_run(pair / "nope.txt", pair / "gt.txt"), "nope.txt")


def test_eval_traj_malformed_line(pair, tmp_path):
    lines = (pair / "est.txt").read_text().splitlines()
    lines[5] = "1.0 2.0 oops"
    (tmp_path / "bad.txt").write_text("\n".join(lines) + "\n")
    _assert_one_line_error(_run(tmp_path / "bad.txt", pair / "gt.txt"), "bad.txt:6")


def test_eval_traj_too_few_shared_timestamps(pair, tmp_path):
    gt = (pair / "gt.txt").read_text().splitlines()
    shifted = []
    for i, line in enumerate(gt):
        v = line.split()
        if i >= 2:
            v[0] = f"{float(v[0]) + 100:.6f}"
        shifted.append(" ".join(v))
    (tmp_path / "far.txt").write_text("\n".join(shifted) + "\n")
    _assert_one_line_error(_run(pair / "est.txt", tmp_path / "far.txt"), "matching timestamps")


def test_eval_traj_usage():
    p = _run("only_one.txt")
    assert p.returncode != 0 and "usage" in p.stderr
