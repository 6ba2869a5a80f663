"""Local collection against Ray collectors, and what shipping one episode costs.

    python scripts/bench/bench_ray.py [--task MVStackLarge-v1] [--env-steps 300] [--encoder mv_dropout]

For each mode (local: one process with a 2-worker vector env; ray: 2 collector actors with one env
each, through a local Ray of 2 CPUs) a short training run from an untrained network (one update per
env step after 64 transitions, no demonstrations) prints env steps/s and updates/s over the whole
run. Then, for one collected episode: its pickled size, and the time of ``ray.put`` plus
``ray.get`` of it in the object store and of an actor call that returns it (the per-episode
overhead the learner pays).
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
from pathlib import Path


def run(mode: str, args, root: Path) -> dict[str, float]:
    from mv_maniskill.agents.learner import LearnerConfig
    from mv_maniskill.agents.trainer import TrainConfig, Trainer

    cfg = TrainConfig(
        task=args.task,
        encoder=args.encoder,
        num_envs=2 if mode == "local" else 1,
        collectors=mode,
        num_collectors=2,
        total_env_steps=args.env_steps,
        learning_starts=64,
        eval_interval=10**9,
        eval_episodes=1,
        checkpoint_interval=10**9,
        output_dir=root,
        run_name=mode,
        progress=False,
        tensorboard=False,
        learner=LearnerConfig(batch_size=args.batch_size, precision="bfloat16"),
    )
    trainer = Trainer(cfg)
    t0 = time.time()
    trainer.run()
    wall = time.time() - t0
    out = {
        "env_steps/s": trainer.env_steps / wall,
        "updates/s": trainer.learner.updates / wall,
        "episodes": trainer.episodes_written,
        "wall_s": wall,
    }
    trainer.close()
    return out


def shipping(root: Path) -> dict[str, float]:
    import ray

    from mv_maniskill.data import EpisodeDir

    folder = EpisodeDir(root / "local" / "episodes")
    ep = folder.read(folder.indices()[0])
    nbytes = len(pickle.dumps(ep, protocol=5))

    @ray.remote
    class Holder:
        def __init__(self, ep):
            self.ep = ep

        def get(self):
            return self.ep

    reps = 20
    t = time.perf_counter()
    for _ in range(reps):
        ray.get(ray.put(ep))
    put_ms = (time.perf_counter() - t) / reps * 1e3
    h = Holder.remote(ep)
    ray.get(h.get.remote())
    t = time.perf_counter()
    for _ in range(reps):
        ray.get(h.get.remote())
    call_ms = (time.perf_counter() - t) / reps * 1e3
    return {"steps": len(ep["action"]), "bytes": nbytes, "put_get_ms": put_ms, "actor_call_ms": call_ms}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="MVStackLarge-v1")
    p.add_argument("--encoder", default="mv_dropout")
    p.add_argument("--env-steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=32)
    args = p.parse_args()
    import ray

    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        rows = {mode: run(mode, args, root) for mode in ("local", "ray")}
        print(f"\n{args.task}, {args.encoder}, {args.env_steps} env steps, batch {args.batch_size}")
        print(f"{'mode':<6} {'env steps/s':>12} {'updates/s':>10} {'episodes':>9} {'wall s':>8}")
        for mode, r in rows.items():
            print(
                f"{mode:<6} {r['env_steps/s']:>12.2f} {r['updates/s']:>10.2f} {r['episodes']:>9} {r['wall_s']:>8.1f}"
            )
        s = shipping(root)
        print(
            f"one episode of {s['steps']} steps: {s['bytes'] / 1e6:.2f} MB pickled, "
            f"put+get {s['put_get_ms']:.1f} ms, actor call returning it {s['actor_call_ms']:.1f} ms "
            f"({s['bytes'] / max(s['steps'], 1) / 1e3:.1f} kB per step)"
        )
    ray.shutdown()


if __name__ == "__main__":
    main()
