"""What an ensemble costs: training time per update and imagined-rollout time, K members against one.

    PYTHONPATH=. python benchmarks/ensemble_speed.py --members 1 5 --updates 60 --repeats 3

Training: one update of ``K`` members (one batched forward/backward, each member its own 32
episodes x 50 steps) against one model, PCM and PAM at the CPU benchmark sizes (``--paper-size``:
the paper's). Rollouts: one imagined step of ``K`` members, either with the same total rows as the
single model (``rows/K`` per member) or with ``rows`` per member (``K x rows`` in all). Runs
alternate between sizes so load from other jobs hits both alike; the table gives medians and the
ratio to ``K = 1``. Synthetic Hopper-shaped data (speed does not depend on the values).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from benchmarks.training_speed import synthetic_dataset
from torchrl_pcm.benchmark_presets import CPU_MODEL
from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.keys import MEMBER
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model


def train_ms_per_update(dataset, conditioned: bool, members: int, updates: int, sizes: dict) -> float:
    torch.manual_seed(0)
    model = build_model(dataset, policy_conditioned=conditioned, ensemble_size=members, **sizes)
    config = TrainingConfig(max_updates=updates, eval_every=10**6, patience=10**6, progress=False,
                            logger=None, checkpoint_every=0)
    trainer = WorldModelTrainer(model, dataset, config)
    trainer._update()  # warm-up (allocations, first-call dispatch)
    t0, m0 = trainer.time_in_model, trainer.updates
    for _ in range(updates):
        trainer._update()
    return 1000 * (trainer.time_in_model - t0) / (trainer.updates - m0)


@torch.no_grad()
def rollout_ms_per_step(dataset, conditioned: bool, members: int, rows: int, steps: int, sizes: dict) -> float:
    torch.manual_seed(0)
    model = build_model(dataset, policy_conditioned=conditioned, ensemble_size=members, **sizes).eval()
    env = PCMEnv(model, termination="none", max_steps=steps)
    policy = TensorDictModule(torch.nn.Linear(model.obs_dim, model.act_dim), ["observation"], ["action"])
    start = TensorDict({"observation": env.sample_initial_observations(rows)}, [rows])
    if members > 1:  # member-major rows, as evaluate lays them out
        start.set(MEMBER, torch.arange(members).repeat_interleave(rows // members).unsqueeze(-1))
    start = env.reset(start, set_state=True)
    env.lean_rollout(policy, 3, start)  # warm-up
    t = time.perf_counter()
    env.lean_rollout(policy, steps, start, break_when_all_done=False)
    return 1000 * (time.perf_counter() - t) / steps


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--updates", type=int, default=60, help="timed updates per measurement")
    parser.add_argument("--rows", type=int, default=1000, help="rollout rows of the single model")
    parser.add_argument("--steps", type=int, default=100, help="timed rollout steps")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--paper-size", action="store_true", help="the paper's sizes, not the CPU presets'")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = {} if args.paper_size else dict(CPU_MODEL)
    dataset = synthetic_dataset(40, 1000)
    base = args.members[0]
    cases = []
    for conditioned in (True, False):
        name = "PCM" if conditioned else "PAM"
        for k in args.members:
            cases.append((f"train {name}", k, "ms/update",
                          lambda k=k, c=conditioned: train_ms_per_update(dataset, c, k, args.updates, sizes)))
        for k in args.members:
            cases.append((f"rollout {name}, {args.rows} rows in all", k, "ms/step",
                          lambda k=k, c=conditioned: rollout_ms_per_step(dataset, c, k, args.rows, args.steps, sizes)))
        for k in args.members:
            cases.append((f"rollout {name}, {args.rows} rows per member", k, "ms/step",
                          lambda k=k, c=conditioned: rollout_ms_per_step(dataset, c, k, args.rows * k, args.steps, sizes)))
    times: dict[tuple, list[float]] = {}
    for _ in range(args.repeats):  # alternate, so a burst of load hits every case alike
        for what, k, unit, fn in cases:
            times.setdefault((what, k, unit), []).append(fn())
    print(f"threads {args.threads}, sizes {'paper' if args.paper_size else 'CPU presets'}, "
          f"median of {args.repeats}\n")
    print(f"| measurement | K | time | x K={base} |")
    print("|---|---|---|---|")
    for (what, k, unit), values in times.items():
        med = statistics.median(values)
        ref = statistics.median(times[(what, base, unit)])
        print(f"| {what} | {k} | {med:.1f} {unit} | {med / ref:.2f} |")


if __name__ == "__main__":
    main()
