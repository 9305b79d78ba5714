"""The stereo revisit stream: order, times and loop truth against hand-computed geometry."""

from __future__ import annotations

import numpy as np
import pytest

from slam.datasets.base import Calibration, DatasetError, Frame, Sequence
from slam.datasets.stereo_revisit import stereo_revisit_stream


class Drive(Sequence):
    """A straight drive along the camera's z axis, `step` m per frame, images tagged with
    (camera, frame) in their first pixels."""

    def __init__(self, n: int, step: float = 1.0, name: str = "drive", baseline=0.5,
                 poses: bool = True, right: bool = True, yaw_deg: float = 0.0):
        self.name, self.fps, self.n, self.step = name, 10.0, n, step
        self.calibration = Calibration(K=np.eye(3), baseline_m=baseline)
        self._poses, self._right, self.yaw = poses, right, np.radians(yaw_deg)

    def __len__(self) -> int:
        return self.n

    def _image(self, side: int, k: int) -> np.ndarray:
        img = np.zeros((4, 4), np.uint8)
        img[0, 0], img[0, 1] = side, k
        return img

    @property
    def gt_poses(self):
        if not self._poses:
            return None
        out = np.tile(np.eye(4), (self.n, 1, 1))
        out[:, 2, 3] = self.step * np.arange(self.n)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        out[1:, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # frames after the first turned
        return out

    def __getitem__(self, k: int) -> Frame:
        return Frame(k, k / self.fps, self._image(1, k),
                     self._image(2, k) if self._right else None)


def test_stream_order_times_and_truth_follow_the_geometry():
    seq, other = Drive(10, step=2.0), Drive(3, name="elsewhere")
    s = stereo_revisit_stream(seq, other, gap_s=100.0, max_distance_m=3.0)
    # distractors' left frames, then the even left frames, then the odd right frames
    tags = [(int(im[0, 0]), int(im[0, 1])) for im in s.images]
    assert tags == [(1, 0), (1, 1), (1, 2)] + [(1, k) for k in (0, 2, 4, 6, 8)] + \
        [(2, k) for k in (1, 3, 5, 7, 9)]
    assert s.n_database == 8 and s.source_frames[8] == ("drive", "right", 1)
    assert np.allclose(s.timestamps[:8], 0.1 * np.arange(8))
    assert np.allclose(s.timestamps[8:], 0.7 + 100.0 + 0.2 * np.arange(5))
    # right frame k sits 0.5 m sideways from left frame k: within 3 m of the left frames
    # k - 1 and k + 1 (2.06 m away), not k - 3 (6.02 m)
    expected = np.zeros((13, 13), np.uint8)
    for j, k in enumerate((1, 3, 5, 7, 9)):
        for i, e in enumerate((0, 2, 4, 6, 8)):
            if abs(e - k) == 1:
                expected[8 + j, 3 + i] = 1
    assert np.array_equal(s.loop_matrix, expected)


def test_truth_keeps_the_viewing_angle_rule():
    s = stereo_revisit_stream(Drive(4, yaw_deg=50.0), max_distance_m=3.0)
    # frame 0 faces z, the others turned 50 deg: only right frames vs left frame 2 qualify
    assert s.loop_matrix[2:].tolist() == [[0, 1, 0, 0], [0, 1, 0, 0]]


@pytest.mark.parametrize("seq, problem", [
    (Drive(10, poses=False), "no ground-truth poses"),
    (Drive(10, right=False), "no right image"),
    (Drive(10, baseline=None), "no stereo baseline"),
    (Drive(3), "at least 4"),
])
def test_bad_sequences_are_refused_by_name(seq, problem):
    with pytest.raises(DatasetError, match=problem) as err:
        stereo_revisit_stream(seq)
    assert "drive" in str(err.value)
