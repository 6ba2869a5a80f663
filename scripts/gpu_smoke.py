"""GPU smoke test: what batched PhysX-GPU simulation and rendering must get right, in one run.

Every check runs even when an earlier one fails, and its outcome goes into one JSON file (``--out``);
the exit code is 1 when any check failed. On a CUDA machine (about 5 minutes on one H100):

    MV_REQUIRE_GPU=1 python -m pytest tests/test_gpu.py && python scripts/gpu_smoke.py --out results/gpu/smoke.json

The same checks run on the CPU backend with one env (``--sim cpu --num-envs 1 --big-envs 0``), where
the checks that need several envs in one simulation are reported as skipped; that is how this script
was exercised before any GPU was lent. Checks, per task at ``--num-envs`` envs unless said:

- ``backend``: the simulation is PhysX GPU and the render device is CUDA (ManiSkill falls back to CPU
  rendering with only a log line);
- ``obs``: rgb uint8 (N, V, H, W, 3) and depth uint16 (N, V, H, W, 1) on the simulation's device;
- ``colours``: each block's top face, projected through every env's own camera intrinsics and
  extrinsics, shows that block's drawn colour in at least 90 % of (env, camera, block) samples, so
  the renderer uses the noisy mounts and the per-episode colours;
- ``partial_reset``: resetting one env changes only its block poses, images and camera parameters,
  and resetting another then gives that one a different layout;
- ``tracking`` (Stacking I): 2 cm commands per axis move the tool by 2 cm within ``TRACK_TOL``
  (the GPU controller takes one Levenberg-Marquardt IK step where the CPU solves IK fully);
- ``teleported_stack`` (Stacking I): a stack placed by hand in envs 0 and 2 is a success exactly there;
- ``oracle``: the batched oracle's success on the first episode of every env, beside the same seeds
  on the CPU (one env at a time), within 15 points (on the CPU backend: the CPU figure alone);
- ``final_frame`` (Stacking I): the collector's episodes end on their true last frame, not on the
  next episode's first;
- ``scale`` (Stacking II at ``--big-envs``): three full resets, one 10-env partial reset, and env
  steps/s at 3 views of 64x64 RGB.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import TASKS
from mv_maniskill.data import atomic_write_text
from mv_maniskill.envs import sync_time_limit
from mv_maniskill.interface import PaperObservationWrapper

TRACK_TOL = 0.002
"""Tracking tolerance (m) per 2 cm command on the GPU controller (the CPU test holds 1 mm)."""
COLOUR_SHARE = 0.9
ORACLE_POINTS = 0.15


def make(task: str, n: int, sim: str, **kw):
    """``n`` envs of ``task`` in one simulation behind ManiSkill's vector wrapper (auto-reset on)."""
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    kw.setdefault("obs_mode", "rgb+depth")
    env = gym.make(
        task,
        num_envs=n,
        sim_backend="physx_cuda" if sim == "gpu" else "physx_cpu",
        render_backend="gpu" if sim == "gpu" else "cpu",
        **kw,
    )
    return ManiSkillVectorEnv(
        PaperObservationWrapper(sync_time_limit(env)), n, auto_reset=True, ignore_terminations=False
    )


class Skip(Exception):
    """A check that cannot run in this configuration (e.g. several envs on the CPU backend)."""


def run_check(results: list, name: str, task: str | None, fn, *args) -> None:
    t = time.perf_counter()
    row: dict = {"check": name, "task": task}
    try:
        out = fn(*args) or {}
        row.update(out)
        row.setdefault("ok", True)
    except Skip as e:
        row.update(ok=None, skipped=str(e))
    except Exception as e:  # a smoke test reports every failure, it does not stop at the first
        row.update(ok=False, error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc(limit=4))
    row["wall_s"] = round(time.perf_counter() - t, 2)
    results.append(row)
    status = {True: "ok", False: "FAIL", None: "skip"}[row["ok"]]
    print(
        f"[{status:>4}] {name:<17} {task or '':<16} {row.get('summary', row.get('error', row.get('skipped', '')))}"
    )


# -- checks ----------------------------------------------------------------------------------------
def check_backend(env, sim: str) -> dict:
    u = env.unwrapped
    sim_backend, cuda_render = str(u.backend.sim_backend), bool(u.backend.render_device.is_cuda())
    want = sim == "gpu"
    return dict(
        ok=(("cuda" in sim_backend) == want) and cuda_render == want,
        sim_backend=sim_backend,
        render_cuda=cuda_render,
        summary=f"sim {sim_backend}, render on CUDA: {cuda_render}",
    )


def check_obs(env, obs, n: int, res: int) -> dict:
    u = env.unwrapped
    v = len(u.cameras)
    rgb, depth = obs["rgb"], obs["depth"]
    ok = (
        tuple(rgb.shape) == (n, v, res, res, 3)
        and rgb.dtype == torch.uint8
        and tuple(depth.shape) == (n, v, res, res, 1)
        and depth.dtype == torch.uint16
        and rgb.device.type == torch.device(u.device).type
    )
    return dict(
        ok=ok,
        rgb=[list(rgb.shape), str(rgb.dtype), str(rgb.device)],
        depth=[list(depth.shape), str(depth.dtype), str(depth.device)],
        summary=f"rgb {tuple(rgb.shape)} {rgb.dtype} on {rgb.device}, depth {depth.dtype}",
    )


def shows_colour(pixel: np.ndarray, ref) -> bool:
    """Whether an RGB pixel (0-255) has the hue of the reference colour (RGBA in [0, 1]): the same
    strongest and weakest channel, and at least a third of its spread (shading darkens, the tan bins
    and the grey floor have little spread)."""
    ref = np.asarray(ref[:3], float) * 255
    p = pixel.astype(float)
    return (
        int(np.argmax(p)) == int(np.argmax(ref))
        and int(np.argmin(p)) == int(np.argmin(ref))
        and (p.max() - p.min()) >= (ref.max() - ref.min()) / 3
    )


def check_colours(env, obs) -> dict:
    from mv_maniskill.framing import project

    u = env.unwrapped
    rgb = obs["rgb"].cpu().numpy()
    res = rgb.shape[2]
    hits, total, per_cam = 0, 0, {}
    for c, name in enumerate(u.cameras):
        cam = u._sensors[name].camera
        ks = cam.get_intrinsic_matrix().cpu().numpy()
        es = cam.get_extrinsic_matrix().cpu().numpy()
        cam_hits = 0
        for k, (actor, colors) in enumerate(u._recolorable):
            half = float(getattr(u, "block_half", 0.025))
            top = actor.pose.p.cpu().numpy() + np.array([0, 0, 0.8 * half])
            for i in range(u.num_envs):
                x, y = project(ks[i], es[i][:3], top[i : i + 1])[0]
                if not (0 <= x < res and 0 <= y < res):
                    continue
                ref = colors[int(u.block_color_idx[i, k])]
                ok = shows_colour(rgb[i, c, int(y), int(x)], ref)
                hits += ok
                cam_hits += ok
                total += 1
        per_cam[name] = cam_hits
    share = hits / max(total, 1)
    return dict(
        ok=share >= COLOUR_SHARE,
        share=share,
        samples=total,
        per_camera_hits=per_cam,
        summary=f"{hits}/{total} projected block tops show their colour ({100 * share:.1f} %)",
    )


def _snapshot(env, obs) -> dict:
    u = env.unwrapped
    return dict(
        blocks=torch.stack([a.pose.p for a, _ in u._recolorable], 1).cpu().clone(),
        cams=u.camera_params.cpu().clone(),
        rgb=obs["rgb"].cpu().clone(),
    )


def check_partial_reset(env, n: int) -> dict:
    if n < 3:
        raise Skip("needs at least 3 envs in one simulation")
    obs, _ = env.reset(seed=0)
    before = _snapshot(env, obs)
    obs, _ = env.reset(options={"env_idx": torch.tensor([1])})
    after = _snapshot(env, obs)
    changed = {}
    for key in before:
        diff = (after[key] - before[key]).float().flatten(1).abs().amax(1) > 1e-6
        changed[key] = diff.nonzero().flatten().tolist()
    only_1 = all(v == [1] for v in changed.values())
    obs, _ = env.reset(options={"env_idx": torch.tensor([2])})
    second = _snapshot(env, obs)
    differ = float((second["blocks"][2] - second["blocks"][1]).abs().max()) > 1e-3
    return dict(
        ok=only_1 and differ,
        changed_envs=changed,
        second_reset_differs=differ,
        summary=f"env 1 reset changed envs {changed}; env 2's new layout differs from env 1's: {differ}",
    )


def check_tracking(env) -> dict:
    u = env.unwrapped
    env.reset(seed=0)
    errs = []
    n = u.num_envs
    for d in ([0.2, 0, 0], [0, 0.2, 0], [0, 0, -0.2], [-0.2, 0, 0], [0, -0.2, 0], [0, 0, 0.2]):
        p0 = u.agent.tcp_pos.clone()
        a = torch.zeros(n, 6, device=u.device)
        a[:, :3] = torch.tensor(d, device=u.device)
        env.step(a)
        want = torch.tensor(d, device=u.device) * u.max_step
        errs.append((u.agent.tcp_pos - p0 - want).abs().amax(0).cpu().numpy())
    per_axis = np.max(errs, 0)
    return dict(
        ok=bool((per_axis < TRACK_TOL).all()),
        max_error_m_per_axis=per_axis.tolist(),
        tolerance_m=TRACK_TOL,
        summary=f"max error per axis {np.round(per_axis * 1000, 2).tolist()} mm for 2 cm commands (tolerance {TRACK_TOL * 1000:.0f} mm)",
    )


def check_teleported_stack(env) -> dict:
    from mani_skill.utils.structs.pose import Pose

    u = env.unwrapped
    n = u.num_envs
    env.reset(seed=1)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[[i for i in (0, 2) if i < n]] = True
    half = float(u.block_half)
    lf = u.bin_poses["left"].to(u.device)
    base = lf + torch.tensor([0, 0, half], device=u.device)
    q = torch.tensor([1.0, 0, 0, 0], device=u.device).expand(n, 4)
    left = torch.where(mask[:, None].to(u.device), base, u.left_block.pose.p)
    right = torch.where(
        mask[:, None].to(u.device),
        base + torch.tensor([0, 0, 2 * half], device=u.device),
        u.right_block.pose.p,
    )
    if u.gpu_sim_enabled:
        u.scene._reset_mask[:] = True  # set_pose on the GPU writes only the envs of the reset mask
    u.left_block.set_pose(Pose.create_from_pq(p=left, q=q))
    u.right_block.set_pose(Pose.create_from_pq(p=right, q=q))
    if u.gpu_sim_enabled:
        u.scene._gpu_apply_all()
        u.scene._gpu_fetch_all()
    info = {}
    for _ in range(5):
        _, _, _, _, info = env.step(torch.zeros(n, 6, device=u.device))
    success = info["success"].cpu().bool()
    return dict(
        ok=bool(torch.equal(success, mask)),
        stacked_envs=mask.nonzero().flatten().tolist(),
        success_envs=success.nonzero().flatten().tolist(),
        summary=f"stacked by hand in {mask.nonzero().flatten().tolist()}, success in {success.nonzero().flatten().tolist()}",
    )


def oracle_success(task: str, n: int, sim: str, seed: int) -> float:
    """Success of the oracle on the first episode of each of ``n`` envs (state observations)."""
    from mv_maniskill.scripted import make_policy

    env = make(task, n, sim, obs_mode="state")
    try:
        policy = make_policy(task, "oracle", n)
        env.reset(seed=seed)
        policy.reset()
        first = torch.full((n,), -1, dtype=torch.int8)
        for _ in range(1000):
            a = torch.as_tensor(policy.act(env), dtype=torch.float32, device=env.unwrapped.device)
            _, _, term, trunc, info = env.step(a)
            done = (term | trunc).cpu()
            if done.any():
                succ = (
                    info["final_info"]["success"].cpu().bool()
                    if "final_info" in info
                    else info["success"].cpu().bool()
                )
                new = done & (first < 0)
                first[new] = succ[new].to(torch.int8)
                policy.reset(done.numpy())
            if bool((first >= 0).all()):
                break
        return float(first.float().mean())
    finally:
        env.close()


def check_oracle(task: str, n: int, sim: str) -> dict:
    if sim != "gpu":  # nothing to compare with: the CPU figure alone, so the path is exercised
        cpu = float(np.mean([oracle_success(task, 1, "cpu", seed=s) for s in range(max(n, 3))]))
        return dict(
            cpu=cpu,
            summary=f"oracle success {100 * cpu:.0f} % on the CPU ({max(n, 3)} episodes); no GPU batch to compare",
        )
    gpu = oracle_success(task, n, "gpu", seed=0)
    cpu = float(np.mean([oracle_success(task, 1, "cpu", seed=s) for s in range(n)]))
    return dict(
        ok=abs(gpu - cpu) <= ORACLE_POINTS,
        gpu=gpu,
        cpu=cpu,
        summary=f"oracle success {100 * gpu:.0f} % batched on the GPU, {100 * cpu:.0f} % on the CPU ({n} episodes each)",
    )


def check_final_frame(task: str, n: int, sim: str, res: int) -> dict:
    from mv_maniskill.agents.collect import Collector

    class Still:
        """Acts with zero displacement and the gripper open: the scene stays at rest."""

        generator = torch.Generator()

        def act(self, obs):
            b = len(obs["gripper"])
            a = np.zeros((b, 6), np.float32)
            a[:, 3] = 1.0
            return a, np.zeros(b, np.float32)

    env = make(task, n, sim, obs_mode="rgb", resolution=res, max_episode_steps=4)
    try:
        col = Collector(env, Still(), list(range(3)))
        eps = []
        for _ in range(6):
            eps += col.step()
        first_of_next = col.buffers[eps[0][0]].frames[0]["rgb"] if eps else None
        ep = eps[0][1]
        last, before = ep["rgb"][-1].astype(int), ep["rgb"][-2].astype(int)
        still = float(np.abs(last - before).mean())
        jump = float(np.abs(last - first_of_next.astype(int)).mean())
        return dict(
            ok=len(ep["action"]) == 4 and still < 1.0 and jump > 2.0,
            episodes=len(eps),
            last_vs_previous=still,
            last_vs_next_first=jump,
            summary=f"{len(eps)} episodes of 4 steps; last frame vs the one before: {still:.2f}, vs the next episode's first: {jump:.2f} (mean abs, 0-255)",
        )
    finally:
        env.close()


def check_scale(n: int, sim: str, res: int) -> dict:
    if n <= 0:
        raise Skip("--big-envs 0")
    task = "MVStackSmall-v1"
    t = time.perf_counter()
    env = make(task, n, sim, obs_mode="rgb", resolution=res)
    build = time.perf_counter() - t
    try:
        resets = []
        for s in range(3):
            t = time.perf_counter()
            env.reset(seed=s)
            resets.append(time.perf_counter() - t)
        t = time.perf_counter()
        env.reset(options={"env_idx": torch.arange(10)})
        partial = time.perf_counter() - t
        u = env.unwrapped
        a = torch.zeros(n, 6, device=u.device)
        env.step(a)
        if u.gpu_sim_enabled:
            torch.cuda.synchronize()
        steps = 20
        t = time.perf_counter()
        for _ in range(steps):
            a[:, :3] = torch.rand(n, 3, device=u.device) * 0.4 - 0.2
            env.step(a)
        if u.gpu_sim_enabled:
            torch.cuda.synchronize()
        rate = n * steps / (time.perf_counter() - t)
        mem = torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else 0.0
        return dict(
            envs=n,
            build_s=build,
            reset_s=resets,
            partial_reset_10_s=partial,
            env_steps_per_s=rate,
            torch_max_memory_gib=mem,
            summary=f"{n} envs: build {build:.1f} s, resets {[round(r, 2) for r in resets]} s, 10-env partial reset {partial:.2f} s, {rate:.0f} env steps/s at 3 x {res}^2 RGB",
        )
    finally:
        env.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", choices=["gpu", "cpu"], default="gpu")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--big-envs", type=int, default=1024, help="envs of the Stacking II scale check (0: skip)")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--out", type=Path, default=Path("results/gpu/smoke.json"))
    args = p.parse_args()
    if args.sim == "gpu" and not torch.cuda.is_available():
        print(
            "error: --sim gpu needs a CUDA device and none was found; use --sim cpu --num-envs 1",
            file=sys.stderr,
        )
        return 2
    unknown = [t for t in args.tasks if t not in TASKS]
    if unknown:
        print(f"error: unknown task {unknown[0]!r}; valid tasks are {', '.join(TASKS)}", file=sys.stderr)
        return 2
    n, res, sim = args.num_envs, args.resolution, args.sim
    results: list[dict] = []
    t0 = time.perf_counter()
    for task in args.tasks:
        try:
            env = make(task, n, sim, resolution=res)
            obs, _ = env.reset(seed=0)
        except Exception as e:
            results.append(dict(check="make", task=task, ok=False, error=f"{type(e).__name__}: {e}"))
            print(f"[FAIL] make              {task:<16} {e}")
            continue
        try:
            run_check(results, "backend", task, check_backend, env, sim)
            run_check(results, "obs", task, check_obs, env, obs, n, res)
            run_check(results, "colours", task, check_colours, env, obs)
            run_check(results, "partial_reset", task, check_partial_reset, env, n)
            if task == "MVStackLarge-v1":
                run_check(results, "tracking", task, check_tracking, env)
                run_check(results, "teleported_stack", task, check_teleported_stack, env)
        finally:
            env.close()
        run_check(results, "oracle", task, check_oracle, task, n, sim)
    if "MVStackLarge-v1" in args.tasks:
        run_check(
            results, "final_frame", "MVStackLarge-v1", check_final_frame, "MVStackLarge-v1", n, sim, res
        )
    run_check(results, "scale", "MVStackSmall-v1", check_scale, args.big_envs, sim, res)
    failed = [r for r in results if r["ok"] is False]
    report = dict(
        sim=sim,
        num_envs=n,
        resolution=res,
        device=torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu",
        torch=torch.__version__,
        wall_s=round(time.perf_counter() - t0, 1),
        failed=len(failed),
        checks=results,
    )
    atomic_write_text(args.out, json.dumps(report, indent=2, default=str))
    print(
        f"\n{len(results) - len(failed)} of {len(results)} checks passed or skipped, {len(failed)} failed; wrote {args.out}"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
