"""Does an imagined rollout earn less than the real one from its first steps, or drift away over time?

    PYTHONPATH=. python benchmarks/imagined_drift.py /tmp/sacrep/pcm-8000 /tmp/sacrep/pam-equal \\
        --targets ppo sac+gauss=0.2 --plot docs/img/imagined-drift-halfcheetah-sac.png

For each finished ``torchrl-pcm benchmark`` run (its saved models, every seed) and each target:
the mean reward per step, in windows of ``--window`` steps, of ``--rollouts`` imagined rollouts
(``PCMEnv`` with the run's settings, from the data's episode starts; mean predictions, or
sampled ones with ``--sample``) against ``--episodes`` real
episodes (``collect``, reset seeds apart from the truth's), and beside them each model's
teacher-forced reward: its one-step prediction along the real episodes (the encoder reading the
real trajectory), what imagination would earn if it never left the real states. A teacher-forced
reward far below the real one is a biased model; a close one with a low imagined reward means
the imagined states left the real ones (compounding error), and the windows say how soon.
``--hold-embedding N`` adds, for PCMs, imagined rollouts whose dynamics read one fixed policy
embedding at every step, the encoder's after ``N`` steps of the first real episode, instead of
the one the encoder reads from the imagined trajectory: if those keep the real gait longer, the
encoder's drift costs the value. For tasks whose episodes never end early (HalfCheetah,
Swimmer); single models. The real episodes only describe; nothing is chosen on them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks._tables import cell, save_figure
from torchrl_pcm.benchmark import make_policies
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.keys import EMBEDDING
from torchrl_pcm.world_model import PolicyConditionedWorldModel


def windowed(reward: torch.Tensor, window: int) -> list[float]:
    """``reward`` ``[rows, T]`` -> the mean reward per step of each ``window``-step slice."""
    return [float(reward[:, t:t + window].mean()) for t in range(0, reward.shape[1], window)]


def imagined(model, seed: str, policy, config: dict, data, rollouts: int, sample: bool,
             embedding: torch.Tensor | None = None) -> torch.Tensor:
    """Imagined rewards ``[rollouts, T]``; with ``embedding``, the dynamics read it at every step."""
    steps = config["eval_max_steps"] or config["max_steps"]
    env = PCMEnv(model, data, env_id=config["env_id"], max_steps=steps, seed=int(seed), batch_size=(rollouts,),
                 sample=sample, member_sampling=config.get("member_sampling", "trajectory"))
    act = policy
    if embedding is not None:
        def act(td):  # the step predicts from the input's embedding, then the encoder reads (s, a)
            return policy(td).set(EMBEDDING, embedding.expand_as(td.get(EMBEDDING)))
    with torch.no_grad():
        td = env.rollout(steps, act, break_when_any_done=False)
    return td["next", "reward"].squeeze(-1)


@torch.no_grad()
def teacher_forced(model, real) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The model's one-step reward (mean prediction) along the real episodes ``[E, T]``, the
    encoder reading the real trajectory: what imagination would earn if it never left the real
    states; and the embeddings it read (``None`` for PAM)."""
    obs, action = real.get("observation"), real.get("action")
    embeddings, _ = model.sequence(obs, action)
    _, reward = model.denormalize_targets(obs, model.predict(obs, action, embeddings).loc)
    return reward.squeeze(-1), embeddings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="finished benchmark --out folders (models saved)")
    parser.add_argument("--data", type=Path, help="the runs' dataset folder (default: RUN/data of the first run)")
    parser.add_argument("--targets", nargs="+", required=True, help="target names of the runs' results.json")
    parser.add_argument("--rollouts", type=int, default=8, help="imagined rollouts per target and model")
    parser.add_argument("--episodes", type=int, default=2, help="real episodes per target")
    parser.add_argument("--window", type=int, default=100, help="steps per window")
    parser.add_argument("--sample", action="store_true",
                        help="imagine with sampled predictions (PCMEnv(sample=True)) instead of the mean")
    parser.add_argument("--hold-embedding", type=int, metavar="N",
                        help="PCMs: also imagine with the embedding held at the encoder's after N steps of "
                             "the first real episode")
    parser.add_argument("--plot", type=Path, help="write reward per step against time here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    first = json.loads((args.runs[0] / "results.json").read_text())
    c = first["config"]
    data = TrajectoryDataset.load(args.data or args.runs[0] / "data")
    policies = make_policies(args.targets, c["env_id"], c["policy_dir"])
    curves = {}  # (target, label) -> windows
    for name, policy in policies.items():
        real = TrajectoryDataset(collect(c["env_id"], {name: policy}, args.episodes, max_steps=c["max_steps"],
                                         seed=10_000, progress=False))
        if (real.episode_lengths != real.episode_lengths[0]).any():
            raise SystemExit(f"{name}: real episodes of different lengths; this script is for tasks that never end early")
        episodes = real.episodes()
        curves[name, "real"] = [windowed(episodes.get(("next", "reward")).squeeze(-1), args.window)]
        for run in args.runs:
            results = json.loads((run / "results.json").read_text())
            for kind, by_seed in results["estimate_details"].items():
                if kind == "FQE":
                    continue
                label = f"{run.name} {kind}"
                for seed in by_seed:
                    model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / f"{kind.lower()}.pt").eval()
                    if model.ensemble_size != 1:
                        raise SystemExit(f"{run}: teacher forcing here takes single models, got an ensemble")
                    rollouts = imagined(model, seed, policy, results["config"], data, args.rollouts, args.sample)
                    curves.setdefault((name, label), []).append(windowed(rollouts, args.window))
                    forced, z = teacher_forced(model, episodes)
                    curves.setdefault((name, f"{label} teacher-forced"), []).append(windowed(forced, args.window))
                    if args.hold_embedding is not None and model.policy_conditioned:
                        held = imagined(model, seed, policy, results["config"], data, args.rollouts, args.sample,
                                        embedding=z[0, args.hold_embedding])
                        curves.setdefault((name, f"{label} z held at real step {args.hold_embedding}"),
                                          []).append(windowed(held, args.window))
    windows = len(next(iter(curves.values()))[0])
    print(f"\nmean reward per step by {args.window}-step window (models: mean ± std over seeds)\n")
    print("| target | source | " + " | ".join(f"{i * args.window}-" for i in range(windows)) + " |")
    print("|---|---|" + "---|" * windows)
    for (name, label), per_seed in curves.items():
        cols = list(zip(*per_seed))
        print(f"| {name} | {label} | " + " | ".join(cell(col, ".2f") if len(col) > 1 else f"{col[0]:.2f}"
                                                   for col in cols) + " |")
    if args.plot:
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(policies), figsize=(5 * len(policies), 3.4), squeeze=False)
        x = [(i + 0.5) * args.window for i in range(windows)]
        for ax, name in zip(axes[0], policies):
            for (target, label), per_seed in curves.items():
                if target == name:
                    style = {"color": "k"} if label == "real" else {"ls": "--"} if "teacher" in label else {}
                    ax.plot(x, torch.tensor(per_seed).mean(0), marker="o", ms=3, label=label, **style)
            ax.set(title=name, xlabel="step", ylabel="mean reward per step")
        axes[0][-1].legend(fontsize=7)
        save_figure(fig, args.plot)


if __name__ == "__main__":
    main()
