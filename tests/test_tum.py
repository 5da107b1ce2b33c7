"""TUM trajectory I/O: round trips, malformed files, quaternions against SciPy and evo."""

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from jaxrig.io import tum


def _random_traj(n=12, seed=0):
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=seed).as_quat()  # xyzw
    q[q[:, 3] < 0] *= -1
    return tum.TumTrajectory(np.sort(rng.uniform(0, 100, n)), rng.normal(0, 10, (n, 3)), q)


def test_write_read_round_trip(tmp_path):
    tr = _random_traj()
    path = tmp_path / "sub" / "traj.txt"
    tum.write_tum(path, tr, header="jaxrig test\nsecond line")
    assert path.read_text().startswith("# jaxrig test\n# second line\n")
    back = tum.read_tum(path)
    assert len(back) == len(tr)
    np.testing.assert_allclose(back.timestamps, tr.timestamps, atol=1e-9)
    np.testing.assert_allclose(back.positions, tr.positions, atol=1e-8)
    np.testing.assert_allclose(back.quats_xyzw, tr.quats_xyzw, atol=1e-8)


def test_evo_reads_what_we_write(tmp_path):
    tr = _random_traj(seed=1)
    tum.write_tum(tmp_path / "t.txt", tr)
    ev = file_interface.read_tum_trajectory_file(str(tmp_path / "t.txt"))
    np.testing.assert_allclose(ev.timestamps, tr.timestamps, atol=1e-9)
    np.testing.assert_allclose(np.stack(ev.poses_se3), tr.matrices(), atol=1e-8)


def test_quaternion_conversions_match_scipy():
    rots = Rotation.random(200, random_state=2)
    # Add rotations near 180 degrees about each axis (every branch of Shepperd's method).
    near_pi = Rotation.from_rotvec(np.pi * np.eye(3) * (1 - 1e-9)) * Rotation.from_rotvec(
        np.full((3, 3), 1e-4)
    )
    rots = Rotation.concatenate([rots, near_pi, Rotation.identity(1)])
    mats = rots.as_matrix()
    np.testing.assert_allclose(tum.quat_xyzw_to_matrix(rots.as_quat()), mats, atol=1e-12)
    q = tum.matrix_to_quat_xyzw(mats)
    want = rots.as_quat()
    want[want[:, 3] < 0] *= -1  # jaxrig's convention: w >= 0
    assert np.all(q[:, 3] >= 0)
    # q and -q are the same rotation: compare up to sign where w == 0.
    sign = np.where(np.sum(q * want, axis=1) < 0, -1.0, 1.0)
    np.testing.assert_allclose(q * sign[:, None], want, atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    # Unnormalised quaternions are normalised first.
    np.testing.assert_allclose(
        tum.quat_xyzw_to_matrix(3.0 * rots.as_quat()[:5]), mats[:5], atol=1e-12
    )


def test_matrices_round_trip():
    tr = _random_traj(seed=3)
    m = tr.matrices()
    assert m.shape == (12, 4, 4)
    np.testing.assert_allclose(m[:, :3, :3], Rotation.from_quat(tr.quats_xyzw).as_matrix(), 1e-12)
    back = tum.TumTrajectory.from_matrices(tr.timestamps, m[:, :3, :])
    np.testing.assert_allclose(back.quats_xyzw, tr.quats_xyzw, atol=1e-10)
    np.testing.assert_allclose(back.positions, tr.positions)


def test_comments_blank_lines_commas_and_sorting(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("# header\n\n2.0 1 2 3 0 0 0 2\n  \n1.0,0,0,0,0,0,0,1\n# trailing comment\n")
    tr = tum.read_tum(p)
    np.testing.assert_array_equal(tr.timestamps, [1.0, 2.0])
    np.testing.assert_array_equal(tr.positions[1], [1, 2, 3])
    np.testing.assert_allclose(tr.quats_xyzw[1], [0, 0, 0, 1])  # normalised


GOOD = "0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "bad_line, needle",
    [
        ("0.2 1 2 3 0 0 1", "expected 8 values"),
        ("0.2 1 2 x 0 0 0 1", "not a number"),
        ("0.2 1 2 nan 0 0 0 1", "non-finite"),
        ("0.2 1 2 3 0 0 0 0", "zero quaternion"),
    ],
)
def test_malformed_line_reports_line_number(tmp_path, bad_line, needle):
    p = tmp_path / "bad.txt"
    p.write_text("# comment\n" + GOOD + bad_line + "\n0.3 0 0 0 0 0 0 1\n")
    with pytest.raises(tum.TrajectoryFormatError, match=rf"bad\.txt:4: {needle}"):
        tum.read_tum(p)
    assert issubclass(tum.TrajectoryFormatError, ValueError)


def test_missing_empty_and_duplicate(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        tum.read_tum(tmp_path / "nope.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(tum.TrajectoryFormatError, match="no poses"):
        tum.read_tum(tmp_path / "empty.txt")
    (tmp_path / "dup.txt").write_text(GOOD + "0.1 1 1 1 0 0 0 1\n")
    want = r"dup\.txt:3: duplicate timestamp 0\.1 \(also on line 2\)"
    with pytest.raises(tum.TrajectoryFormatError, match=want):
        tum.read_tum(tmp_path / "dup.txt")
