"""ManiSkill's quaternion and pose arithmetic (``mani_skill.utils.geometry.rotation_conversions``,
``Pose``) in numpy float32, the same operations in the same order, so the same bits: for the CPU
backend's per-step work, where each of ManiSkill's tiny torch calls costs more than the arithmetic
(tests/test_controllers.py compares every function here with ManiSkill's on random inputs).

Arrays are batched: quaternions (N, 4) real part first, points (N, 3), float32.
"""

from __future__ import annotations

import numpy as np

_INVERT = np.array([1, -1, -1, -1], dtype=np.float32)
"""rotation_conversions.quaternion_invert's factors."""


def quaternion_raw_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) products ``a b`` (``quaternion_raw_multiply``)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    ow = aw * bw - ax * bx - ay * by - az * bz
    ox = aw * bx + ax * bw + ay * bz - az * by
    oy = aw * by - ax * bz + ay * bw + az * bx
    oz = aw * bz + ax * by - ay * bx + az * bw
    return np.stack((ow, ox, oy, oz), -1)


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The product with a non-negative real part (``quaternion_multiply``)."""
    ab = quaternion_raw_multiply(a, b)
    return np.where(ab[:, 0:1] < 0, -ab, ab)


def quaternion_apply(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) points ``p`` rotated by ``q`` (``quaternion_apply``)."""
    pq = np.concatenate((np.zeros((len(p), 1), dtype=p.dtype), p), axis=1)
    return quaternion_raw_multiply(quaternion_raw_multiply(q, pq), q * _INVERT)[:, 1:]


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices (``quaternion_to_matrix``; its sum of squares in index order)."""
    r, i, j, k = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    sq = q * q
    two_s = 2.0 / (((sq[:, 0] + sq[:, 1]) + sq[:, 2]) + sq[:, 3])
    o = np.stack(
        (
            1 - two_s * (j * j + k * k),
            two_s * (i * j - k * r),
            two_s * (i * k + j * r),
            two_s * (i * j + k * r),
            1 - two_s * (i * i + k * k),
            two_s * (j * k - i * r),
            two_s * (i * k - j * r),
            two_s * (j * k + i * r),
            1 - two_s * (i * i + j * j),
        ),
        -1,
    )
    return o.reshape(len(q), 3, 3).astype(np.float32, copy=False)


def rotate_points(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(N, K, 3) ``torch.einsum("nij,nkj->nki", rot, pos)`` of (N, 3, 3) ``rot`` and (N, K, 3) ``pos``:
    each entry's three products summed in index order, as torch's kernel does."""
    r = rot[:, None]
    return np.stack(
        [
            (r[..., i, 0] * pos[..., 0] + r[..., i, 1] * pos[..., 1]) + r[..., i, 2] * pos[..., 2]
            for i in range(3)
        ],
        -1,
    )


def pose_inv(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Pose.inv`` of the pose ``(p, q)``, as ``(p, q)``."""
    qi = np.concatenate((q[:, :1], -q[:, 1:]), axis=1)
    return quaternion_apply(qi, -p), qi


def pose_mul(p1, q1, p2, q2) -> tuple[np.ndarray, np.ndarray]:
    """``Pose.__mul__`` of ``(p1, q1)`` and ``(p2, q2)`` (same batch size), as ``(p, q)``."""
    return p1 + quaternion_apply(q1, p2), quaternion_multiply(q1, q2)
