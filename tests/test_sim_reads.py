"""The batched simulation reads of :mod:`mv_maniskill.scene` (what the success tests and the state
observation read every step) give exactly ManiSkill's own per-object values, contact forces of a
real grasp included."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import scene as sc
from mv_maniskill.scripted import make_policy


def test_batched_reads_equal_maniskills_own_bit_for_bit():
    env = gym.make("MVInsertion-v1", obs_mode="state")
    u = env.unwrapped
    policy = make_policy("MVInsertion-v1", "oracle")
    env.reset(seed=0)
    policy.reset(seed=0)
    fingers = (u.agent.finger1_link, u.agent.finger2_link)
    objs = [*u.blocks, u.fixture, u.bins["left"], u.bins["right"]]
    pairs = [(f, o) for o in objs for f in fingers] + [
        (u.blocks[0], u.bins["right"]),
        (u.bins["right"], u.blocks[1]),
    ]
    touched = grasped = 0
    for _ in range(40):
        _, _, term, trunc, _ = env.step(policy.act(env)[0])
        want = torch.stack(
            [torch.linalg.norm(u.scene.get_pairwise_contact_forces(a, b), dim=-1) for a, b in pairs], 1
        )
        got = sc.contact_force_norms(u.scene, pairs)
        assert torch.equal(got, want)
        touched += int((want > 0).sum())
        grasp = torch.stack([u.agent.is_grasping(b) for b in u.blocks], 1)
        assert torch.equal(u.agent.grasping(u.blocks), grasp)
        grasped += int(grasp.sum())
        assert torch.equal(sc.actor_positions(objs), torch.stack([o.pose.p for o in objs], 1))
        assert torch.equal(sc.actor_pose(u.fixture).raw_pose, u.fixture.pose.raw_pose)
        assert torch.equal(sc.link_position(u.agent.tcp), u.agent.tcp.pose.p)
        lin, ang = sc.actor_speeds(u.blocks)
        static = torch.stack([b.is_static(lin_thresh=0.05, ang_thresh=1.0) for b in u.blocks], 1)
        assert torch.equal((lin <= 0.05) & (ang <= 1.0), static)
        for k, b in enumerate(u.blocks):
            assert torch.equal(lin[:, k], torch.linalg.norm(b.linear_velocity, axis=1))
            assert torch.equal(ang[:, k], torch.linalg.norm(b.angular_velocity, axis=1))
        # the CPU backend's numpy reads and the numpy success tests give the tensors' numbers
        assert np.array_equal(sc.actor_positions(objs, native=True), sc.actor_positions(objs).numpy())
        assert np.array_equal(sc.actor_pose(u.fixture, native=True), u.fixture.pose.raw_pose.numpy())
        assert np.array_equal(
            u.released_and_still(u.blocks, native=True), u.released_and_still(u.blocks).numpy()
        )
        pos, raw = sc.actor_positions(u.blocks, native=True), sc.actor_pose(u.fixture, native=True)
        rel = u._in_fixture_frame(pos, raw)
        assert rel.tobytes() == u._in_fixture_frame(torch.from_numpy(pos), u.fixture.pose).numpy().tobytes()
        assert np.array_equal(u.fixture_in_left_bin(raw), u.fixture_in_left_bin(u.fixture.pose).numpy())
        assert np.array_equal(u.in_bin(pos, "left"), u.in_bin(torch.from_numpy(pos), "left").numpy())
        if term or trunc:
            break
    env.close()
    assert touched > 20 and grasped > 5  # the episode had contacts and a grasp to compare
    assert np.isfinite(float(got.sum()))
