"""Does a benchmark's data cover its targets? Real target states outside the data, and the data's best return.

    PYTHONPATH=. python benchmarks/target_coverage.py /tmp/rep/hopper-pcm-8000 /tmp/rep/halfcheetah-pcm-8000
    PYTHONPATH=. python benchmarks/target_coverage.py /tmp/cal/hc-sac --plot docs/img/coverage-halfcheetah-sac.png

For each finished ``torchrl-pcm benchmark`` run: the behaviour data's best discounted episode
return against each target's true value, and the share of the target's real states (a few
episodes in the simulator, seeds apart from the truth's) that lie outside the model's clamp
range (the data's observation range widened by ``PCMEnv``'s default ``obs_margin``, 10% of the
span) in at least one dimension. A model cannot imagine such a state: a target that lives there
is valued from the data's edge. ``--margins M ...`` then rolls the run's saved models out
again with those clamp margins (``PCMEnv(obs_margin=M)``), the same OPE otherwise: if the error
falls as the range widens, the clamp binds. The true values only describe; nothing is chosen
on them (the benchmark's default margin is not changed by this). ``--plot PATH`` draws, per
run, every data episode's discounted return in the data's order (for a training run's data:
the run's progress) against the targets' true values.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from benchmarks._tables import cell, data_folders, runs_parser, save_figure
from torchrl_pcm.benchmark import make_policies
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.evaluation import behaviour_values, discounted_return, evaluate
from torchrl_pcm.metrics import absolute_error
from torchrl_pcm.world_model import PolicyConditionedWorldModel

MARGIN = 0.1  # PCMEnv's default obs_margin


def coverage(run: Path, data_dir: Path, episodes: int):
    results = json.loads((run / "results.json").read_text())
    c = results["config"]
    data = TrajectoryDataset.load(data_dir)
    obs = data.data["observation"]
    low, high = obs.min(0).values, obs.max(0).values
    low, high = low - MARGIN * (high - low), high + MARGIN * (high - low)
    best = max(behaviour_values(data, c["gamma"]).values())
    names = list(results["true_values"])
    policies = make_policies(names, c["env_id"], c["policy_dir"])
    print(f"\n{run.name}: {data.num_episodes} episodes, best discounted return in the data {best:.0f}\n")
    print("| target | true value | above the data's best | real states outside the clamp range |")
    print("|---|---|---|---|")
    for name in names:
        real = collect(c["env_id"], {name: policies[name]}, episodes, max_steps=c["max_steps"], seed=10_000,
                       progress=False)["observation"]
        outside = ((real < low) | (real > high)).any(-1).float().mean().item()
        value = results["true_values"][name]["value"]
        print(f"| {name} | {value:.0f} | {'yes' if value > best else 'no'} | {100 * outside:.0f}% |")
    return results, data, policies


def margins(run: Path, results: dict, data, policies: dict, obs_margins: list[float]) -> None:
    c, names = results["config"], list(results["true_values"])
    truth = [results["true_values"][n]["value"] for n in names]
    print(f"\n{run.name}: OPE abs. error (mean ± std over seeds) by clamp margin\n")
    print("| method | " + " | ".join(f"margin {m:g}" for m in obs_margins) + " |")
    print("|---|" + "---|" * len(obs_margins))
    for kind, by_seed in results["estimate_details"].items():
        if kind == "FQE":
            continue
        cells = []
        for m in obs_margins:
            errors = []
            for seed in by_seed:
                model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / f"{kind.lower()}.pt").eval()
                env = PCMEnv(model, data, env_id=c["env_id"], max_steps=c["eval_max_steps"] or c["max_steps"],
                             obs_margin=m, member_sampling=c.get("member_sampling", "trajectory"), seed=int(seed))
                est = evaluate(env, policies, num_rollouts=c["num_rollouts"], gamma=c["gamma"], seed=int(seed),
                               max_steps=c["eval_max_steps"] or c["max_steps"], progress=False)
                errors.append(absolute_error(truth, [est[n].value for n in names]))
            cells.append(cell(errors))
        print(f"| {kind} | " + " | ".join(cells) + " |")


def plot_returns(found: list, path: Path) -> None:
    """One panel per run: each data episode's discounted return in data order, the targets' true values as lines."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(found), figsize=(5.5 * len(found), 3.6), squeeze=False)
    for ax, (run, (results, data, _)) in zip(axes[0], found):
        gamma = results["config"]["gamma"]
        rewards = data.padded.get(("next", "reward")).squeeze(-1)
        returns = discounted_return(rewards, gamma)[0]
        ax.plot(returns.numpy(), ".", ms=3, color="0.3", label="data episodes")
        for i, (name, truth) in enumerate(results["true_values"].items()):
            ax.axhline(truth["value"], lw=1, color=f"C{i}", label=name)
        ax.set(title=f"{run.name}: {data.num_episodes} episodes", xlabel="episode, in the data's order",
               ylabel=f"discounted return (gamma {gamma})")
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    save_figure(fig, path)


def main() -> None:
    parser = runs_parser(__doc__, "finished benchmark --out folders (with data/)")
    parser.add_argument("--episodes", type=int, default=2, help="real episodes per target")
    parser.add_argument("--margins", type=float, nargs="*", default=[],
                        help="clamp margins to re-evaluate the run's saved models with (e.g. 0.1 0.5 2)")
    parser.add_argument("--plot", type=Path, help="write the data's returns against the targets' values here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    found = []
    for run, folder in zip(args.runs, data_folders(parser, args.runs, args.data)):
        found.append((run, coverage(run, folder, args.episodes)))
        if args.margins:
            margins(run, *found[-1][1], args.margins)
    if args.plot:
        plot_returns(found, args.plot)


if __name__ == "__main__":
    main()
