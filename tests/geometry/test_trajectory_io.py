"""TUM trajectory IO: `t tx ty tz qx qy qz qw` (xyzw on disk), T_wc in memory."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.geometry.trajectory_io import poses_to_tum, read_tum, tum_to_poses, write_tum


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    return T


def test_write_read_round_trip(tmp_path):
    poses = _poses(7)
    write_tum(tmp_path / "t.tum", [0.5 * i for i in range(7)], list(poses))
    ts, back = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(ts, 0.5 * np.arange(7))
    np.testing.assert_allclose(back, poses, atol=1e-8)


def test_disk_order_is_xyzw_with_qw_non_negative(tmp_path):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.5]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    write_tum(tmp_path / "t.tum", [1.0], [T])
    values = [float(v) for v in (tmp_path / "t.tum").read_text().split()]
    assert values[:4] == [1.0, 1.0, 2.0, 3.0]
    np.testing.assert_allclose(values[4:], Rotation.from_matrix(T[:3, :3]).as_quat(), atol=1e-9)  # scipy: xyzw
    rows = poses_to_tum(_poses(50, seed=2))
    assert (rows[:, 6] >= 0).all()
    np.testing.assert_allclose(tum_to_poses(rows), _poses(50, seed=2), atol=1e-12)


def test_unnormalised_quaternions_and_comments_are_read(tmp_path):
    (tmp_path / "t.tum").write_text("# timestamp tx ty tz qx qy qz qw\n0 1 2 3 0 0 0 2\n")
    ts, poses = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(poses[0], np.array([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]]))


@pytest.mark.parametrize("text", ["0 1 2 3 0 0 0\n", "0 1 2 3 0 0 0 0\n", "a b c\n"])
def test_malformed_files_raise_value_error_naming_the_file(tmp_path, text):
    (tmp_path / "t.tum").write_text(text)
    with pytest.raises(ValueError, match="t.tum"):
        read_tum(tmp_path / "t.tum")


def test_empty_file_gives_no_poses(tmp_path):
    write_tum(tmp_path / "t.tum", [], [])
    ts, poses = read_tum(tmp_path / "t.tum")
    assert ts.shape == (0,) and poses.shape == (0, 4, 4)
