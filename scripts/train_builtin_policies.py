"""Train the built-in policy ladder with Augmented Random Search (ARS V2-t).

Linear policies ``action = clip(M @ normalise(obs), -1, 1)`` with running observation
normalisation, trained by basic random search over M (Mania, Guy and Recht, 2018: "Simple random
search provides a competitive approach to reinforcement learning", variant V2-t). Snapshots of the
policy at chosen iterations are written in the ``mlp-policy/1`` format (one linear layer with a
zero bias and a ``clip`` activation, plus ``obs_norm``), so that
``torchrl_pcm.policies.load_policy`` loads them. Each snapshot is then evaluated with the
deterministic policy (10 episodes, horizon 1000, reset seeds 10_000..10_009) and the results are
written to ``README.md`` in the output directory.

Everything is seeded; the run is single-threaded numpy (a few minutes on one CPU core). The
algorithm is :class:`torchrl_pcm.data.ars.ARS`, the one that
``torchrl_pcm.data.replay_run.collect_training_run`` records as a dataset.

Usage::

    python scripts/train_builtin_policies.py --env Hopper-v5 --prefix hopper_ars \
        --iterations 0,5,10,20,40,80,160 --out torchrl_pcm/policies/builtin_data/Hopper-v5
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from torchrl_pcm.data.ars import ARS, OBS_CLIP, OBS_EPS, linear_episode, linear_normaliser

FORMAT = "mlp-policy/1"
EVAL_SEED0 = 10_000


def save_snapshot(out: Path, name: str, env_id: str, weight, mean, var, info: dict) -> None:
    act_dim, obs_dim = weight.shape
    arrays = {
        "layer0.weight": weight.astype(np.float32),
        "layer0.bias": np.zeros(act_dim, np.float32),
        "obs_norm.mean": mean.astype(np.float32),
        "obs_norm.var": var.astype(np.float32),
    }
    np.savez(out / f"{name}.npz", **arrays)
    meta = {
        "format": FORMAT,
        "name": name,
        "env_id": env_id,
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "layers": [{"weight": "layer0.weight", "bias": "layer0.bias", "activation": "clip"}],
        "output_range": [-1.0, 1.0],
        "time_feature": None,
        "obs_norm": {"mean": "obs_norm.mean", "var": "obs_norm.var", "epsilon": OBS_EPS, "clip": OBS_CLIP},
        "source": "torchrl_pcm scripts/train_builtin_policies.py (ARS V2-t, linear policy)",
        "training": info,
    }
    (out / f"{name}.json").write_text(json.dumps(meta, indent=1) + "\n")


def evaluate(env, weight, mean, var, episodes, horizon, gamma):
    norm = linear_normaliser(mean, var)
    und, disc, lens = [], [], []
    for i in range(episodes):
        ep = linear_episode(env, weight.astype(np.float32), norm, EVAL_SEED0 + i, horizon, gamma=gamma)
        und.append(ep.total_return)
        disc.append(ep.discounted_return)
        lens.append(ep.length)
    return np.array(und), np.array(disc), np.array(lens)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--prefix", default="hopper_ars")
    p.add_argument("--iterations", default="0,5,10,20,40,80,160",
                   help="comma-separated ARS iterations at which to save a snapshot")
    p.add_argument("--out", default="torchrl_pcm/policies/builtin_data/Hopper-v5")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--directions", type=int, default=8, help="N, directions per iteration")
    p.add_argument("--top", type=int, default=4, help="b, best directions used per update")
    p.add_argument("--step-size", type=float, default=0.01, help="alpha")
    p.add_argument("--noise", type=float, default=0.025, help="nu, exploration noise")
    p.add_argument("--alive-bonus", type=float, default=1.0,
                   help="subtracted from each training reward (ARS trick for Hopper); 0 to disable")
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--gamma", type=float, default=0.995)
    args = p.parse_args(argv)

    snapshots = sorted({int(s) for s in args.iterations.split(",") if s.strip()})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make(args.env)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    ars = ARS(obs_dim, act_dim, directions=args.directions, top=args.top, step_size=args.step_size,
              noise=args.noise, alive_bonus=args.alive_bonus, seed=args.seed)
    t0 = time.time()
    saved = []
    for it in range(max(snapshots) + 1):
        if it in snapshots:
            name = f"{args.prefix}_{it:03d}"
            info = {"algorithm": "ARS V2-t", "iteration": it, "episodes": ars.episodes,
                    "env_steps": ars.env_steps, "seed": args.seed}
            save_snapshot(out, name, args.env, ars.weight, ars.obs_mean, ars.obs_var, info)
            saved.append((name, it, ars.episodes, ars.weight.copy(), ars.obs_mean.copy(), ars.obs_var.copy()))
            print(f"[{time.time() - t0:7.1f}s] saved {name} (iteration {it}, {ars.episodes} episodes)", flush=True)
        if it == max(snapshots):
            break
        rollouts = ars.iterate(env, args.horizon)
        if it % 10 == 0:
            print(f"[{time.time() - t0:7.1f}s] it {it:4d} mean shaped return "
                  f"{np.mean([r['shaped_return'] for r in rollouts]):8.1f}", flush=True)

    rows = []
    for name, it, eps, w, mean, var in saved:
        und, disc, lens = evaluate(env, w, mean, var, args.eval_episodes, args.horizon, args.gamma)
        se = lambda a: a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else 0.0  # noqa: E731
        rows.append((name, it, eps, und.mean(), se(und), disc.mean(), se(disc), lens.mean()))
        print(f"{name}: undiscounted {und.mean():.1f} +- {se(und):.1f}, discounted {disc.mean():.1f}, "
              f"length {lens.mean():.0f}", flush=True)
    elapsed = time.time() - t0
    lines = [
        f"# Built-in policies for {args.env}",
        "",
        "Linear policies trained by Augmented Random Search (ARS V2-t) with",
        "`scripts/train_builtin_policies.py`, saved in the `mlp-policy/1` format",
        "(load with `torchrl_pcm.policies.load_builtin_policy`). Generated by:",
        "",
        "```",
        f"python scripts/train_builtin_policies.py --env {args.env} --prefix {args.prefix} "
        f"--iterations {','.join(map(str, snapshots))} --directions {args.directions} --top {args.top} "
        f"--step-size {args.step_size} --noise {args.noise} --alive-bonus {args.alive_bonus} "
        f"--horizon {args.horizon} --seed {args.seed} --out {args.out}",
        "```",
        "",
        f"Training settings: N={args.directions} directions, b={args.top}, alpha={args.step_size}, "
        f"nu={args.noise}, alive bonus subtracted={args.alive_bonus}, horizon {args.horizon}; "
        f"{elapsed:.0f} s on one CPU core.",
        "",
        f"Deterministic evaluation: {args.eval_episodes} episodes, horizon {args.horizon}, reset seeds "
        f"{EVAL_SEED0}..{EVAL_SEED0 + args.eval_episodes - 1}, mean +- standard error "
        f"(gymnasium {gym.__version__}).",
        "",
        f"| name | ARS iteration | training episodes | undiscounted return | discounted, gamma {args.gamma} | mean length |",
        "|---|---|---|---|---|---|",
    ]
    for name, it, eps, um, us, dm, ds, ln in rows:
        lines.append(f"| {name} | {it} | {eps} | {um:.0f} ± {us:.0f} | {dm:.0f} ± {ds:.0f} | {ln:.0f} |")
    (out / "README.md").write_text("\n".join(lines) + "\n")
    print(f"done in {elapsed:.0f} s; wrote {out / 'README.md'}")


if __name__ == "__main__":
    main()
