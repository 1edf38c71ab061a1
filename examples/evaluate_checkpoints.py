"""Offline evaluation of TorchRL policy checkpoints with a policy-conditioned model (PCM).

You have a few policy checkpoints saved with ``torch.save(module)`` (say, snapshots of a
training run) and an offline dataset, but no access to the real system. This script

1. makes a few checkpoints itself when none are given (``--checkpoint``), so it runs out of the
   box: ``TensorDictModule(nn.Sequential(Linear, Hardtanh))`` modules initialised from the
   built-in ARS policies' weights, some with seeded weight noise, written with ``torch.save``;
2. loads each checkpoint with ``torch.load(path, weights_only=False)``;
3. collects a behaviour dataset in the simulator (or loads one with ``--data``) and trains a PCM
   on it (or loads one with ``--model``);
4. prints each checkpoint's estimated value and bootstrap interval from ``torchrl_pcm.evaluate``
   (imagined rollouts in the model), and with ``--true-values`` the simulator's Monte-Carlo
   value from ``torchrl_pcm.evaluation.true_value`` next to it, for comparison only.

Run from the repository root (a few minutes on 2 CPU cores)::

    python examples/evaluate_checkpoints.py --true-values
    python examples/evaluate_checkpoints.py --checkpoint runs/ckpt_010.pt --checkpoint runs/ckpt_020.pt \\
        --data runs/evaluate_checkpoints/data --model runs/evaluate_checkpoints/pcm.pt
    # seconds, for a smoke test:
    python examples/evaluate_checkpoints.py --episodes 2 --max-steps 50 --max-updates 20 \\
        --eval-max-steps 20 --num-rollouts 2 --true-values --true-value-episodes 1

The dataset and model are saved under ``--out`` (``data/``, ``pcm.pt``), so a second run can
reuse them with ``--data`` / ``--model``. The defaults train only briefly (a CPU budget): expect
a coarse estimate; ``--max-updates 5000`` and more episodes give a better model.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import _args  # the examples' shared Args -> argparse helper (examples/_args.py)
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_pcm
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.evaluation.true_value import true_value
from torchrl_pcm.keys import DEFAULT_GAMMA
from torchrl_pcm.metrics import rank_correlation, regret_at_k
from torchrl_pcm.policies import load_builtin_policy, make_policy


@dataclasses.dataclass
class Args:
    env_id: str = _args.arg("Hopper-v5", "gymnasium task")
    checkpoint: tuple[str, ...] = _args.arg((), "a torch.save(module) file (repeat the flag); none: make a few")
    make: tuple[str, ...] = _args.arg(
        ("hopper_ars_040", "hopper_ars_100:0.3", "hopper_ars_160", "hopper_ars_300", "hopper_ars_300:0.5"),
        "checkpoints to make when none are given: BUILTIN_NAME[:WEIGHT_NOISE] (noise relative to the weights' std)")
    behaviour: tuple[str, ...] = _args.arg(
        ("builtin:hopper_ars_010+gauss=0.3", "builtin:hopper_ars_040+gauss=0.2",
         "builtin:hopper_ars_100+gauss=0.4", "builtin:hopper_ars_160+gauss=0.1",
         "builtin:hopper_ars_300+gauss=0.1", "random"),
        "policy specs that collect the offline data (see `torchrl-pcm --help` for the syntax)")
    data: str = _args.arg("", "load a saved TrajectoryDataset directory instead of collecting")
    model: str = _args.arg("", "load a saved world model (.pt) instead of training")
    episodes: int = _args.arg(10, "dataset episodes per behaviour policy")
    max_steps: int = _args.arg(1000, "dataset episode length limit")
    max_updates: int = _args.arg(1500, "PCM training updates")
    hidden_size: int = _args.arg(128, "PCM dynamics width (the paper uses 200; smaller trains faster on a CPU)")
    num_rollouts: int = _args.arg(10, "imagined rollouts per checkpoint", aliases=("--rollouts",))
    eval_max_steps: int = _args.arg(1000, "imagined (and real) steps per rollout", aliases=("--horizon",))
    gamma: float = _args.arg(DEFAULT_GAMMA, "discount")
    deterministic: bool = _args.arg(True, "act with the policy's mode (matters for stochastic actors)")
    sample: bool = _args.arg(False, "sample imagined steps from the model's predicted Gaussian, not its mean")
    true_values: bool = _args.arg(False, "also measure each checkpoint's true value in the simulator")
    true_value_episodes: int = _args.arg(5, "simulator episodes per checkpoint for --true-values")
    out: str = _args.arg("runs/evaluate_checkpoints", "where checkpoints, data, model and results.json go")
    seed: int = _args.arg(0, "one seed for everything")
    # one thread: these networks are small, and extra threads on a busy machine slow torch down
    threads: int = _args.arg(1, "torch threads (0: torch's default)")
    progress: bool = _args.arg(False, "show progress bars")


def parse_args(argv=None) -> Args:
    return _args.parse_args(Args, __doc__.split("\n\n")[0], argv)


def make_checkpoints(a: Args, folder: Path) -> list[Path]:
    """Write ``torch.save(module)`` checkpoints built from the built-in policies (``--make``).

    A built-in policy is ``clip(W (obs - mean) / sqrt(var + eps) + b, -1, 1)``; folding the
    normalisation into the layer gives a plain ``nn.Linear`` (exact while ``|normalised obs|``
    stays under the format's clip of 1000), so the checkpoint is an ordinary TorchRL module
    that needs nothing from this package to load.
    """
    folder.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator().manual_seed(a.seed)
    paths = []
    for recipe in a.make:
        name, _, noise = recipe.partition(":")
        builtin = load_builtin_policy(a.env_id, name)
        net = builtin.module
        if len(net.layers) != 1 or net.activation_names != ["clip"]:
            raise ValueError(f"--make {recipe!r}: expected a linear built-in policy with a clip output")
        inv_std = 1.0 / torch.sqrt(net.obs_var + net.obs_epsilon)
        w = net.layers[0].weight.detach() * inv_std
        b = net.layers[0].bias.detach() - w @ net.obs_mean
        if noise:  # a worse "checkpoint": seeded noise, relative to the weights' own scale
            scale = float(noise) * w.std()
            w = w + scale * torch.randn(w.shape, generator=generator)
            b = b + scale * torch.randn(b.shape, generator=generator)
        linear = nn.Linear(w.shape[1], w.shape[0])
        with torch.no_grad():
            linear.weight.copy_(w)
            linear.bias.copy_(b)
        module = TensorDictModule(nn.Sequential(linear, nn.Hardtanh()),
                                  in_keys=["observation"], out_keys=["action"])
        if not noise:  # the folding must not change the policy: check it on random observations
            obs = torch.randn(64, w.shape[1]) * 2.0
            td = TensorDict(observation=obs, batch_size=[64])
            gap = (module(td.clone())["action"] - builtin(td.clone())["action"]).abs().max().item()
            assert gap < 1e-4, f"folded {name} differs from the built-in policy by {gap}"
        path = folder / f"ckpt_{recipe.replace(':', '_noise')}.pt"
        torch.save(module, path)
        paths.append(path)
    return paths


def main(a: Args) -> dict:
    if a.threads:
        torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    # 1. Checkpoints: given ones, or a few made from the built-in policies.
    paths = [Path(p) for p in a.checkpoint] or make_checkpoints(a, out / "checkpoints")

    # 2. Load them as a TorchRL user would. weights_only=False unpickles arbitrary code: only
    # load files you trust. make_policy("ckpt.pt", env_id) does the same (plus perturbation
    # specs such as "ckpt.pt+gauss=0.1").
    checkpoints = {}
    for path in paths:
        module = torch.load(path, map_location="cpu", weights_only=False)
        if isinstance(module, nn.Module) and not isinstance(module, TensorDictModuleBase):
            module = TensorDictModule(module, in_keys=["observation"], out_keys=["action"])
        if not isinstance(module, TensorDictModuleBase):
            raise TypeError(f"{path}: expected a torch.save'd module, got {type(module).__name__}")
        if path.stem in checkpoints:
            raise ValueError(f"two checkpoints are named {path.stem!r}: rename one of the files")
        checkpoints[path.stem] = module.eval()
    print(f"{len(checkpoints)} checkpoints: {', '.join(checkpoints)}")

    # 3. The world model. A saved model remembers its env id and its data's episode starts, so
    # evaluating with --model needs no dataset at all.
    if a.model:
        model = torchrl_pcm.PolicyConditionedWorldModel.load(a.model)
        if model.env_id not in (None, a.env_id):
            raise ValueError(f"--model {a.model} was trained on {model.env_id}, not {a.env_id}")
        print(f"model: {a.model}")
    else:
        if a.data:
            dataset = TrajectoryDataset.load(a.data)
        else:
            behaviour = dict(make_policy(spec, a.env_id) for spec in a.behaviour)
            dataset = TrajectoryDataset(collect(a.env_id, behaviour, a.episodes, a.max_steps,
                                                seed=a.seed, progress=a.progress))
            dataset.save(out / "data", overwrite=True)
        print(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions")
        config = torchrl_pcm.TrainingConfig(max_updates=a.max_updates, seed=a.seed, logger=None,
                                           progress=a.progress)
        model = torchrl_pcm.train(dataset, config=config, hidden_size=a.hidden_size,
                                  encoder_hidden_size=64, embedding_size=16, decoder_hidden_size=128)
        model.save(out / "pcm.pt")
        print(f"trained PCM ({a.max_updates} updates): {out / 'pcm.pt'}")

    # 4. Off-policy evaluation: every checkpoint from the same seeded starts (common random
    # numbers make the comparison between checkpoints sharper than each value alone). The
    # interval is a bootstrap over the imagined rollouts: it measures the spread of returns over
    # starting states (and model noise with --sample), not the model's own error, so expect the
    # true value to fall outside it when the model is off.
    mode = ExplorationType.DETERMINISTIC if a.deterministic else ExplorationType.RANDOM
    estimates = torchrl_pcm.evaluate(model, checkpoints, num_rollouts=a.num_rollouts, max_steps=a.eval_max_steps,
                                     gamma=a.gamma, seed=a.seed, progress=a.progress,
                                     exploration_type=mode, sample=a.sample)

    # 5. Optional ground truth, only to judge the estimates: this is what offline evaluation
    # avoids doing on a real system.
    truth = {}
    if a.true_values:
        with set_exploration_type(mode):
            truth = {n: true_value(a.env_id, p, a.true_value_episodes, gamma=a.gamma,
                                   max_steps=a.eval_max_steps, seed=a.seed, name=n)
                     for n, p in checkpoints.items()}

    head = "| checkpoint | PCM estimate | 95% CI | mean length |"
    head += " true value | in CI |" if truth else ""
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, e in estimates.items():
        row = f"| {name} | {e.value:.1f} | [{e.ci_low:.1f}, {e.ci_high:.1f}] | {e.mean_length:.0f} |"
        if truth:
            v = truth[name].value
            row += f" {v:.1f} | {'yes' if e.ci_low <= v <= e.ci_high else 'no'} |"
        lines.append(row)
    results = {"args": dataclasses.asdict(a), "estimates": {n: e.to_dict() for n, e in estimates.items()}}
    if truth:
        names = list(checkpoints)
        v, w = [truth[n].value for n in names], [estimates[n].value for n in names]
        summary = {"mean_absolute_error": sum(abs(x - y) for x, y in zip(v, w)) / len(v)}
        if len(names) >= 2 and max(v) > min(v):
            summary["regret@1"] = regret_at_k(v, w, 1)  # normalised by the true range
            summary["spearman"] = rank_correlation(v, w) if max(w) > min(w) else float("nan")
        lines += ["", ", ".join(f"{k} {x:.3f}" for k, x in summary.items())]
        results["true_values"] = {n: t.to_dict() for n, t in truth.items()}
        results["summary"] = summary
    table = "\n".join(lines)
    print("\n" + table)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"\nresults: {out / 'results.json'} ({time.perf_counter() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    main(parse_args())
