"""Episode video frames: the views side by side, masked views grey, the text band readable to its end."""

import numpy as np

from mv_maniskill.video import BAND_LINE, BAND_PITCH, episode_frames


def _episode(views: int, steps: int = 3, res: int = 64) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    action = np.zeros((steps, 6), np.float32)
    action[-1, 5] = 1.0  # the last action terminates: the longest command word
    return {
        "rgb": rng.integers(0, 256, (steps + 1, views, res, res, 3), dtype=np.uint8),
        "action": action,
        "gripper": np.ones((steps + 1, 1), np.float32),  # "gripper closed", the longer state
        "success": np.array(True),
    }


def _text_columns(frames: list[np.ndarray], top: int) -> np.ndarray:
    """Columns of the band below row ``top`` where put_text_on_image drew green text on black."""
    band = np.stack(frames)[:, top:].astype(int)
    green = (band[..., 1] > 100) & (band[..., 0] < 60) & (band[..., 2] < 60)
    return np.where(green.any(axis=(0, 1)))[0]


def test_three_views_at_4x_keep_one_text_line():
    frames = episode_frames(_episode(3), ["shoulder", "left", "right"], [True, False, True], scale=4)
    assert len(frames) == 4 and frames[0].shape == (256 + BAND_LINE, 3 * 256, 3)
    left = frames[0][100:200, 256 + 20 : 256 + 200].astype(int)
    assert (left == 128).all()  # the masked view: a grey panel
    cols = _text_columns(frames, 256)
    # the longest line, "step 2/3   gripper closed   next: terminate", from ManiSkill's 10-px margin to
    # about x=410 (about 9 px a character): inside the 768-px frame
    assert cols.min() >= 10 and 250 < cols.max() < 3 * 256 - 60


def test_a_single_view_wraps_the_text_so_the_outcome_is_not_cut_off():
    frames = episode_frames(_episode(1), ["shoulder"], scale=4)
    # 256 px cannot hold "step 2/3   gripper closed   next: terminate" (about 410 px): one field per line
    assert {f.shape for f in frames} == {(256 + BAND_LINE + 2 * BAND_PITCH, 256, 3)}
    cols = _text_columns(frames, 256)
    assert cols.max() < 256 - 40  # no line runs to the frame's edge ("next: terminate" ends near x=150)
    last = frames[-1][256 + BAND_LINE + BAND_PITCH - 6 :].astype(int)  # the third line: the outcome
    assert ((last[..., 1] > 100) & (last[..., 0] < 60)).sum() > 50
