"""Offline policy selection: rank candidate policies by their value inside a PCM.

Which of several candidate policies should be deployed, judged from offline data only? This
script

1. builds the candidates from policy specs: by default the built-in ARS ladder plus perturbed
   copies; ``--policy`` replaces them (zoo files, ``torch.save`` modules, SB3 checkpoints, ...);
2. collects a behaviour dataset with other policies (or loads ``--data``) and trains a PCM on it
   (or loads ``--model``);
3. ranks the candidates with ``torchrl_pcm.select`` (imagined rollouts, common starts) and
   prints the ranking table;
4. with ``--check``, measures every candidate's true value in the simulator and reports how good
   the ranking was: regret@1 (true-value loss of the top pick, as a fraction of the true range;
   0 is best) and Spearman rank correlation (1 is best).

Run from the repository root (a few minutes on 2 CPU cores)::

    python examples/rank_policies.py --check
    python examples/rank_policies.py --check --policy ../shared/zoo/Hopper-v5/ppo \\
        --policy ../shared/zoo/Hopper-v5/sac --policy ../shared/zoo/Hopper-v5/a2c \\
        --policy ../shared/zoo/Hopper-v5/sac+eps=0.3
    # seconds, for a smoke test:
    python examples/rank_policies.py --episodes 2 --max-steps 50 --max-updates 20 --eval-max-steps 20 \\
        --num-rollouts 2 --check --true-value-episodes 1

The candidates are held out of the behaviour data by default (noisy copies collect it), as in
a real selection problem. A briefly trained model (the default budget) ranks coarsely;
``--max-updates 5000`` and more episodes give a better model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import _args  # the examples' shared Args -> argparse helper (examples/_args.py)
import torch

import torchrl_pcm
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.evaluation.true_value import true_value
from torchrl_pcm.keys import DEFAULT_GAMMA
from torchrl_pcm.policies import make_policy


@dataclasses.dataclass
class Args:
    env_id: str = _args.arg("Hopper-v5", "gymnasium task")
    policy: tuple[str, ...] = _args.arg(
        ("builtin:hopper_ars_010", "builtin:hopper_ars_040", "builtin:hopper_ars_100",
         "builtin:hopper_ars_160", "builtin:hopper_ars_300", "builtin:hopper_ars_300+gauss=0.3",
         "builtin:hopper_ars_160+param=0.05", "builtin:hopper_ars_100+eps=0.2"),
        "a candidate policy spec (repeat the flag), e.g. ../shared/zoo/Hopper-v5/ppo or ckpt.pt")
    behaviour: tuple[str, ...] = _args.arg(
        ("builtin:hopper_ars_010+gauss=0.3", "builtin:hopper_ars_040+gauss=0.2",
         "builtin:hopper_ars_100+gauss=0.4", "builtin:hopper_ars_160+gauss=0.1",
         "builtin:hopper_ars_300+gauss=0.1", "random"),
        "policy specs that collect the offline data")
    data: str = _args.arg("", "load a saved TrajectoryDataset directory instead of collecting")
    model: str = _args.arg("", "load a saved world model (.pt) instead of training")
    episodes: int = _args.arg(10, "dataset episodes per behaviour policy")
    max_steps: int = _args.arg(1000, "dataset episode length limit")
    max_updates: int = _args.arg(1500, "PCM training updates")
    num_rollouts: int = _args.arg(10, "imagined rollouts per candidate", aliases=("--rollouts",))
    eval_max_steps: int = _args.arg(1000, "imagined (and real) steps per rollout", aliases=("--horizon",))
    gamma: float = _args.arg(DEFAULT_GAMMA, "discount")
    check: bool = _args.arg(False, "measure true values in the simulator: regret@1 and Spearman")
    true_value_episodes: int = _args.arg(5, "simulator episodes per candidate for --check")
    out: str = _args.arg("runs/rank_policies", "where data, model and results.json go")
    seed: int = _args.arg(0, "one seed for everything")
    # one thread: these networks are small, and extra threads on a busy machine slow torch down
    threads: int = _args.arg(1, "torch threads (0: torch's default)")
    progress: bool = _args.arg(False, "show progress bars")


def parse_args(argv=None) -> Args:
    return _args.parse_args(Args, __doc__.split("\n\n")[0], argv)


def main(a: Args) -> dict:
    if a.threads:
        torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    # 1. Candidates. make_policy gives (name, TorchRL module); the name comes from the spec
    # (e.g. "hopper_ars_300+gauss=0.3", or "ppo" for a zoo file), or from a trailing "@NAME".
    candidates = dict(make_policy(spec, a.env_id) for spec in a.policy)
    if len(candidates) != len(a.policy):
        raise ValueError(f"two --policy specs give the same name; name them with @NAME: {list(a.policy)}")

    # 2. World model. A saved model remembers its env id and its data's episode starts.
    if a.model:
        model = torchrl_pcm.PolicyConditionedWorldModel.load(a.model)
        if model.env_id not in (None, a.env_id):
            raise ValueError(f"--model {a.model} was trained on {model.env_id}, not {a.env_id}")
    else:
        if a.data:
            dataset = TrajectoryDataset.load(a.data)
        else:
            behaviour = dict(make_policy(spec, a.env_id) for spec in a.behaviour)
            overlap = sorted(set(behaviour) & set(candidates))
            if overlap:
                print(f"note: candidates {overlap} also collected the data (not held out)")
            dataset = TrajectoryDataset(collect(a.env_id, behaviour, a.episodes, a.max_steps,
                                                seed=a.seed, progress=a.progress))
            dataset.save(out / "data", overwrite=True)
        print(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions")
        config = torchrl_pcm.TrainingConfig(max_updates=a.max_updates, seed=a.seed, logger=None,
                                           progress=a.progress)
        model = torchrl_pcm.train(dataset, config=config, hidden_size=128, encoder_hidden_size=64,
                                  embedding_size=16, decoder_hidden_size=128)
        model.save(out / "pcm.pt")

    # 3. Ground truth first if asked, so that select() can score its own ranking. It never
    # influences the ranking, which uses the model's estimates only.
    truth = None
    if a.check:
        truth = {n: true_value(a.env_id, p, a.true_value_episodes, gamma=a.gamma,
                               max_steps=a.eval_max_steps, seed=a.seed, name=n)
                 for n, p in candidates.items()}

    # 4. Rank: every candidate is rolled out from the same seeded starts in one batched call.
    result = torchrl_pcm.select(model, candidates, true_values=truth, num_rollouts=a.num_rollouts,
                                max_steps=a.eval_max_steps, gamma=a.gamma, seed=a.seed, progress=a.progress)
    print("\n" + result.table(digits=1))
    print(f"\nselected: {result.best}")
    if truth is not None:
        best_true = max(truth, key=lambda n: truth[n].value)
        regret, spearman = result.metrics["regret@1"], result.metrics["rank_correlation"]
        print(f"truly best: {best_true}; regret@1 {regret:.3f} (0 = the best was picked), "
              f"Spearman {spearman:.3f}" + (" (undefined: constant estimates)" if math.isnan(spearman) else ""))
    results = {"args": dataclasses.asdict(a), **result.to_dict()}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"results: {out / 'results.json'} ({time.perf_counter() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    main(parse_args())
