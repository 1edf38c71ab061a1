"""CEM-MPC planning time per action against the raw compute of the same model steps.

For each model, in one process and interleaved:

- ``plan``: one call of :class:`torchrl_pcm.planning.CEMController` (one real action: the real
  encoder update, ``optim_steps`` rounds of truncated-normal sampling, ``planning_horizon`` steps
  on all candidates, elite selection and the smoothed update);
- ``raw``: the bare floor, ``optim_steps x planning_horizon`` bare model calls (dynamics head and
  encoder update on plain tensors) at batch ``[1, num_candidates]`` with the same modules, the encoder state tiled the same way, pre-sampled
  actions, eval mode and no autograd.

The ratio ``plan / raw`` is the planner's overhead (target <= 1.1). Each model runs a
one-iteration warm-up pair, then ``--repeats`` pairs, alternating which of the two goes first;
the table shows medians of the process CPU time (``time.process_time``; with one torch thread
it is the compute itself and hardly moved by other processes on a shared machine) and of the
wall time. Models are untrained (the speed does not depend on the weights). The true simulator is timed separately (``--true-steps``) as seconds per
simulator step, from which its time per action follows.

Run (about 40 s of CPU; 1 to 2 minutes of wall time on 2 shared CPU cores)::

    PYTHONPATH=. python benchmarks/mpc_speed.py

Paper settings are the defaults (500 candidates, horizon 30, 25 iterations, 50 elites).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from benchmarks._bare import bare_step
from torchrl_pcm.planning import CEMController, MujocoDynamics, WorldModelDynamics
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

ENV = "HalfCheetah-v5"
OBS_DIM, ACT_DIM = 17, 6
SMALL = dict(hidden_size=64, encoder_hidden_size=32, embedding_size=16, decoder_hidden_size=64)


def raw_steps(model, obs, history, actions, optim_steps):
    """The floor: optim_steps x planning_horizon bare model calls (dynamics head + encoder
    update, plain tensors) on the [1, K] candidate batch."""
    K, H = actions.shape[1], actions.shape[2]
    with torch.no_grad():
        for _ in range(optim_steps):
            o = obs[:, None].expand(1, K, OBS_DIM)
            s = None if history is None else history.unsqueeze(1).expand(1, K)
            for t in range(H):
                o, _, s = bare_step(model, o, actions[:, :, t], s)


def bench_model(name, model, args):
    model.eval()
    ctrl = CEMController(WorldModelDynamics(model, env_id=ENV), planning_horizon=args.planning_horizon,
                         num_candidates=args.num_candidates, top_k=args.top_k,
                         optim_steps=args.optim_steps, seed=0)
    g = torch.Generator().manual_seed(0)
    obs_seq = torch.randn(args.repeats + 2, OBS_DIM, generator=g)
    actions = torch.rand(1, args.num_candidates, args.planning_horizon, ACT_DIM, generator=g) * 2 - 1
    history = model.initial_state((1,))
    # warm-up (lazy allocations, first-call costs) with a single CEM iteration
    ctrl.optim_steps = 1
    ctrl(TensorDict({"observation": obs_seq[-1]}, []))
    ctrl.optim_steps = args.optim_steps
    raw_steps(model, obs_seq[-1][None], history, actions, 1)
    wall = {"plan": [], "raw": []}
    cpu = {"plan": [], "raw": []}
    for i in range(args.repeats):
        td = TensorDict({"observation": obs_seq[i]}, [])
        # alternate which of the pair runs first, so drifting machine load hits both alike
        for which in ("plan", "raw") if i % 2 == 0 else ("raw", "plan"):
            w0, c0 = time.perf_counter(), time.process_time()
            if which == "plan":
                ctrl(td)
            else:
                raw_steps(model, obs_seq[i][None], history, actions, args.optim_steps)
            wall[which].append(time.perf_counter() - w0)
            cpu[which].append(time.process_time() - c0)
    params = sum(p.numel() for p in model.parameters())
    med = statistics.median
    return dict(name=name, params=params,
                plan_wall=med(wall["plan"]), raw_wall=med(wall["raw"]),
                plan_cpu=med(cpu["plan"]), raw_cpu=med(cpu["raw"]),
                ratio_cpu=med(cpu["plan"]) / med(cpu["raw"]),
                ratio_wall=med(wall["plan"]) / med(wall["raw"]))


def bench_true(args):
    dyn = MujocoDynamics(ENV)
    g = torch.Generator().manual_seed(0)
    n_cand = max(1, args.true_steps // args.planning_horizon)
    actions = torch.rand(1, n_cand, args.planning_horizon, ACT_DIM, generator=g) * 2 - 1
    state = dyn.initial(torch.zeros(1, OBS_DIM))
    t0 = time.perf_counter()
    dyn.rollout(state, actions)
    per_step = (time.perf_counter() - t0) / (n_cand * args.planning_horizon)
    return per_step, per_step * args.optim_steps * args.num_candidates * args.planning_horizon


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-candidates", type=int, default=500)
    p.add_argument("--planning-horizon", type=int, default=30)
    p.add_argument("--optim-steps", type=int, default=25)
    p.add_argument("--top-k", type=int, default=50)
    p.add_argument("--repeats", type=int, default=2, help="timed calls per model (after a warm-up)")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (1 avoids oversubscription)")
    p.add_argument("--true-steps", type=int, default=3000, help="simulator steps to time (0: skip)")
    p.add_argument("--models", default="pcm,pam,pcm-small", help="comma list of pcm, pam, pcm-small, pam-small")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"HalfCheetah-v5 shapes, {args.num_candidates} candidates, horizon {args.planning_horizon}, "
          f"{args.optim_steps} iterations, {args.top_k} elites, torch threads {args.threads}")
    builders = {
        "pcm": lambda: WorldModelConfig(OBS_DIM, ACT_DIM),
        "pam": lambda: WorldModelConfig(OBS_DIM, ACT_DIM, policy_conditioned=False),
        "pcm-small": lambda: WorldModelConfig(OBS_DIM, ACT_DIM, **SMALL),
        "pam-small": lambda: WorldModelConfig(OBS_DIM, ACT_DIM, policy_conditioned=False, **SMALL),
    }
    rows = []
    for name in args.models.split(","):
        if name not in builders:
            raise SystemExit(f"unknown model {name!r}; expected one of {sorted(builders)}")
        rows.append(bench_model(name, PolicyConditionedWorldModel(builders[name]()), args))
    print("\n| model | params | plan s/action (CPU / wall) | raw model compute s (CPU / wall) "
          "| plan / raw (CPU) | plan / raw (wall) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['params']:,} | {r['plan_cpu']:.2f} / {r['plan_wall']:.2f} | "
              f"{r['raw_cpu']:.2f} / {r['raw_wall']:.2f} | {r['ratio_cpu']:.2f} | {r['ratio_wall']:.2f} |")
    if args.true_steps > 0:
        per_step, per_action = bench_true(args)
        print(f"\ntrue simulator (MujocoDynamics, sequential): {per_step * 1e6:.1f} us per step "
              f"-> {per_action:.1f} s per action at these settings")


if __name__ == "__main__":
    main()
