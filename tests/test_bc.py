"""Behaviour cloning (mv_maniskill.agents.bc): the fit, the decoded commands, saving and loading."""

import numpy as np
import pytest
import torch

from mv_maniskill.agents.bc import BCConfig, BCNet, BCPolicy, demo_transitions, fit_bc, load_bc, save_bc


def reach_episodes(n: int, rng: np.random.Generator) -> list[dict]:
    """Episodes of a proportional reacher in a 7-number state (gripper bit, tool, target): the action
    moves half the way to the target (in decimetres, clipped to 1), closes within 1 cm, and
    terminates once closed. Every second episode failed and moves away instead."""
    eps = []
    for k in range(n):
        tool, target = rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.2, 0.2, 3)
        states, actions, closed = [], [], 0.0
        for _ in range(12):
            states.append(np.concatenate([[closed], tool, target]))
            d = np.clip((target - tool) * 5.0, -1, 1) * (1 if k % 2 == 0 else -1)
            near = np.abs(target - tool).max() < 0.01
            term = closed == 1.0
            actions.append(
                np.concatenate([d * (not term), [0.0 if near else 1.0, 1.0 if near else 0.0, float(term)]])
            )
            tool = tool + d * 0.1
            closed = 1.0 if near else closed
        states.append(np.concatenate([[closed], tool, target]))
        eps.append(
            dict(
                state=np.array(states, np.float32),
                action=np.array(actions, np.float32),
                success=np.array(k % 2 == 0),
            )
        )
    return eps


def test_the_clone_fits_the_successful_episodes_only_and_decodes_one_distinct_command(tmp_path):
    eps = reach_episodes(400, np.random.default_rng(0))
    s, a = demo_transitions(eps)
    assert len(s) == 200 * 12  # the failed half (moving away) is left out
    net, losses = fit_bc(s, a, BCConfig(updates=1500, hidden=64))
    assert losses["bc/disp_mse"] < 0.02
    test = reach_episodes(20, np.random.default_rng(1))[::2]
    ts, ta = demo_transitions(test)
    act = net.act(torch.as_tensor(ts)).numpy()
    moving = ta[:, 5] == 0
    # on unseen episodes (measured: 0.07), against 0.25 for standing still
    err, still = np.abs(act[moving, :3] - ta[moving, :3]).mean(), np.abs(ta[moving, :3]).mean()
    assert err < 0.1 and err < 0.4 * still
    assert (act[:, 3] + act[:, 4] == 1).all()  # one of open and close, never both or neither
    assert (act[act[:, 5] == 1, :3] == 0).all()  # a terminating step moves nothing
    assert (act[:, 5] == ta[:, 5]).mean() > 0.95 and (act[:, 4] == ta[:, 4]).mean() > 0.9
    # saved and loaded, it acts the same; a file that is not a clone is refused in one line
    save_bc(net, BCConfig(hidden=64), tmp_path / "c.bc.pt")
    again = BCPolicy(load_bc(tmp_path / "c.bc.pt")).act({"state": ts})[0]
    np.testing.assert_array_equal(again, act)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a behaviour-cloning file") as e:
        load_bc(tmp_path / "bad.pt")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="no behaviour-cloning file"):
        load_bc(tmp_path / "missing.pt")


def test_no_successful_episode_and_bad_settings_are_refused():
    eps = reach_episodes(4, np.random.default_rng(0))[1::2]
    with pytest.raises(ValueError, match="no successful demonstration"):
        demo_transitions(eps)
    assert len(demo_transitions(eps, successes_only=False)[0]) == 24
    with pytest.raises(ValueError, match="BC updates must be >= 1"):
        BCConfig(updates=0)
    with pytest.raises(ValueError, match="BC lr"):
        BCConfig(lr=float("nan"))
    assert BCNet(7).act(torch.zeros(2, 7)).shape == (2, 6)
