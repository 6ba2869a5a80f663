"""Record scripted episodes (the oracle's and the demonstrator's) as flat arrays, for the bit-identity
test of the env (tests/test_episode_identity.py): every action, reward, termination flag, state
observation and ``info`` entry of every step, and after the reset each camera's parameters
(``get_sensor_params``) and its mount's pose.

The reference file was made from the base commit 61c05c6 (before the env-speed work),
checked out at /tmp/base61 (``git worktree add --detach /tmp/base61 61c05c6``), with

    PYTHONPATH=/tmp/base61 LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python tests/episode_record.py \
        tests/data/episodes_61c05c6.npz

(this file uses only what that commit already had: ``gym.make``, ``make_policy``, the env's attributes).
"""

from __future__ import annotations

import sys

import numpy as np

SEEDS = {"oracle": (0, 1), "demo": (0, 1, 2)}
"""Episode seeds per policy kind, on each task."""


def _np(x) -> np.ndarray:
    return x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)


def record_task(task: str) -> dict[str, np.ndarray]:
    """``key -> array`` for every episode of ``task`` (keys ``task/kind/seed/field``), one env for all."""
    import gymnasium as gym
    import torch

    import mv_maniskill  # noqa: F401  (registers the tasks)
    from mv_maniskill.scripted import make_policy

    torch.set_num_threads(1)
    out: dict[str, np.ndarray] = {}
    env = gym.make(task, obs_mode="state")
    try:
        for kind, seeds in SEEDS.items():
            for seed in seeds:
                policy = make_policy(task, kind, seed=seed)
                obs, info = env.reset(seed=seed)
                policy.reset(seed=seed)
                u = env.unwrapped
                steps: dict[str, list] = {"obs": [_np(obs)[0]]}
                # the cameras' parameters as ManiSkill reports them, then the mounts' poses
                for name, params in u.get_sensor_params().items():
                    for k, v in params.items():
                        out[f"{task}/{kind}/{seed}/sensor_param/{name}/{k}"] = _np(v)
                for name in u.cameras:
                    out[f"{task}/{kind}/{seed}/camera/{name}"] = _np(u.camera_mounts[name].pose.raw_pose)
                for k, v in info.items():
                    if hasattr(v, "cpu"):
                        steps.setdefault(f"info/{k}", []).append(_np(v)[0])
                for _ in range(1000):
                    a = policy.act(env)[0]
                    obs, r, te, tr, info = env.step(a)
                    steps.setdefault("action", []).append(np.asarray(a))
                    steps.setdefault("reward", []).append(_np(r)[0])
                    steps.setdefault("terminated", []).append(_np(te)[0])
                    steps.setdefault("truncated", []).append(_np(tr)[0])
                    steps["obs"].append(_np(obs)[0])
                    for k, v in info.items():
                        if hasattr(v, "cpu"):
                            steps.setdefault(f"info/{k}", []).append(_np(v)[0])
                    if bool(_np(te)[0]) or bool(_np(tr)[0]):
                        break
                for k, v in steps.items():
                    out[f"{task}/{kind}/{seed}/{k}"] = np.stack(v)
    finally:
        env.close()
    return out


def record_all() -> dict[str, np.ndarray]:
    from mv_maniskill import TASKS

    out: dict[str, np.ndarray] = {}
    for task in TASKS:
        out.update(record_task(task))
    return out


if __name__ == "__main__":
    arrays = record_all()
    np.savez_compressed(sys.argv[1], **arrays)
    print(f"{len(arrays)} arrays -> {sys.argv[1]}")
