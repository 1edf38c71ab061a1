"""Offline policy selection: which IQL checkpoint to deploy? (paper section 6.2.2, Table 1)

A user has an offline dataset and trains an offline RL agent (TorchRL's IQL) on it. Which of the
last N checkpoints should be deployed, without touching the real system? This script

1. loads (or collects) a dataset,
2. trains IQL (``torchrl.objectives.IQLLoss``, a TanhNormal ``ProbabilisticActor``, Q and value
   networks) and saves a deterministic policy at each of the last ``num_checkpoints`` epochs,
3. ranks the checkpoints by PCM, PAM and FQE value estimates (and "last epoch"),
4. measures the checkpoints' true values in the simulator (only to score the selections), and
5. reports the paper's performance gain ``(V_selected - mean V) / (max V - mean V)``
   (1: the best checkpoint was picked, 0: no better than a random pick).

Run (from the repository root; a few minutes on a CPU with the defaults)::

    PYTHONPATH=. python examples/select_checkpoints.py
    PYTHONPATH=. python examples/select_checkpoints.py --run-dir runs/ope-hopper   # reuse a benchmark run

``--run-dir`` points at a ``torchrl-pcm benchmark`` output directory: its dataset and its
seed-0 PCM/PAM models are reused instead of collecting and training new ones.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import IQLLoss, SoftUpdate

from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.evaluation.true_value import true_value
from torchrl_pcm.keys import DEFAULT_GAMMA
from torchrl_pcm.policies import make_policy
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model
from torchrl_pcm.world_model import PolicyConditionedWorldModel

ZOO = Path(__file__).resolve().parents[1].parent / "shared" / "zoo"


@dataclasses.dataclass
class Args:
    """Settings (small defaults: a few minutes on 2 CPU cores)."""

    env_id: str = "Hopper-v5"
    run_dir: str | None = None           # reuse a `torchrl-pcm benchmark` run (dataset + seed-0 PCM/PAM)
    behaviour: tuple[str, ...] = ("a2c", "a2c+gauss=0.3", "sac", "sac+eps=0.5", "trpo",
                                  "trpo+gauss=0.6", "random")
    policy_dir: str = str(ZOO / "Hopper-v5")
    episodes_per_policy: int = 10
    max_steps: int = 1000
    # IQL
    epochs: int = 20
    updates_per_epoch: int = 100
    num_checkpoints: int = 8             # the last N epochs are the candidates
    batch_size: int = 256
    lr: float = 3e-4
    hidden: int = 256
    expectile: float = 0.7
    temperature: float = 3.0
    iql_gamma: float = 0.99
    # world models (when not reused) and evaluation
    model_updates: int = 600
    model: tuple[tuple[str, int], ...] = (("hidden_size", 128), ("encoder_hidden_size", 64),
                                          ("embedding_size", 16), ("decoder_hidden_size", 128))
    gamma: float = DEFAULT_GAMMA
    rollouts: int = 10
    true_value_episodes: int = 10
    fqe_steps: int = 2500
    methods: tuple[str, ...] = ("PCM", "PAM", "FQE")
    seed: int = 0
    out_dir: str = "runs/select-checkpoints"


def get_dataset(a: Args, out: Path) -> TrajectoryDataset:
    if a.run_dir:
        return TrajectoryDataset.load(Path(a.run_dir) / "data")
    specs = [str(Path(a.policy_dir) / s) if (Path(a.policy_dir) / f"{s.split('+')[0]}.json").is_file() else s
             for s in a.behaviour]
    policies = dict(make_policy(s, a.env_id) for s in specs)
    dataset = TrajectoryDataset(collect(a.env_id, policies, a.episodes_per_policy, a.max_steps, seed=a.seed))
    dataset.save(out / "data", overwrite=True)
    return dataset


# ----------------------------------------------------------------------------- IQL
class Normalize(nn.Module):
    """Fixed observation standardisation (dataset statistics), so checkpoints take raw observations."""

    def __init__(self, mean, std):
        super().__init__()
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())

    def forward(self, obs):
        return (obs - self.mean) / self.std


class QNet(nn.Module):
    def __init__(self, norm, obs_dim, act_dim, hidden):
        super().__init__()
        self.norm = norm
        self.mlp = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[hidden, hidden])

    def forward(self, obs, action):
        return self.mlp(torch.cat([self.norm(obs), action], -1))


class TanhMean(nn.Module):
    """The deterministic policy of a TanhNormal actor: ``tanh(loc)`` (bounds [-1, 1])."""

    def __init__(self, actor_net):
        super().__init__()
        self.actor_net = actor_net

    def forward(self, obs):
        loc, _ = self.actor_net(obs)
        return torch.tanh(loc)


def train_iql(a: Args, dataset: TrajectoryDataset, out: Path) -> dict[str, Path]:
    """Train IQL; save ``torch.save(policy module)`` after each of the last N epochs."""
    torch.manual_seed(a.seed)
    obs_dim, act_dim = dataset.obs_dim, dataset.act_dim
    obs = dataset.data.get("observation")
    norm = Normalize(obs.mean(0), obs.std(0).clamp_min(1e-3))
    actor_net = nn.Sequential(copy.deepcopy(norm), MLP(in_features=obs_dim, out_features=2 * act_dim,
                                                       num_cells=[a.hidden, a.hidden]),
                              NormalParamExtractor())
    spec = Bounded(-torch.ones(act_dim), torch.ones(act_dim), (act_dim,))
    actor = ProbabilisticActor(TensorDictModule(actor_net, ["observation"], ["loc", "scale"]),
                               in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal)
    qvalue = ValueOperator(QNet(copy.deepcopy(norm), obs_dim, act_dim, a.hidden),
                           in_keys=["observation", "action"], out_keys=["state_action_value"])
    value = ValueOperator(nn.Sequential(copy.deepcopy(norm), MLP(in_features=obs_dim, out_features=1,
                                                                 num_cells=[a.hidden, a.hidden])),
                          in_keys=["observation"], out_keys=["state_value"])
    loss = IQLLoss(actor, qvalue, value, loss_function="l2", expectile=a.expectile,
                   temperature=a.temperature)
    loss.make_value_estimator(gamma=a.iql_gamma)
    target = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), lr=a.lr)

    data = dataset.data.select("observation", "action", ("next", "observation"), ("next", "reward"),
                               ("next", "done"), ("next", "terminated"))
    # keep actions strictly inside the TanhNormal support (log-prob at exactly +-1 is huge)
    data.set("action", data.get("action").clamp(-1 + 1e-4, 1 - 1e-4))
    g = torch.Generator().manual_seed(a.seed)
    policy = TensorDictModule(TanhMean(actor_net), ["observation"], ["action"])
    checkpoints = {}
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    for epoch in range(1, a.epochs + 1):
        t = time.perf_counter()
        for _ in range(a.updates_per_epoch):
            batch = data[torch.randint(len(data), (a.batch_size,), generator=g)]
            losses = loss(batch)
            total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_value"]
            optim.zero_grad()
            total.backward()
            optim.step()
            target.step()
        print(f"IQL epoch {epoch}/{a.epochs}: actor {losses['loss_actor'].item():.3f}, "
              f"Q {losses['loss_qvalue'].item():.3f}, V {losses['loss_value'].item():.3f} "
              f"({time.perf_counter() - t:.1f} s)", flush=True)
        if epoch > a.epochs - a.num_checkpoints:
            path = out / "checkpoints" / f"iql_epoch{epoch:03d}.pt"
            torch.save(copy.deepcopy(policy), path)
            checkpoints[f"epoch{epoch:03d}"] = path
    return checkpoints


# ----------------------------------------------------------------------------- estimates
def world_model(a: Args, kind: str, dataset: TrajectoryDataset) -> PolicyConditionedWorldModel:
    if a.run_dir:
        return PolicyConditionedWorldModel.load(Path(a.run_dir) / "seed0" / f"{kind.lower()}.pt")
    torch.manual_seed(a.seed)
    model = build_model(dataset, policy_conditioned=kind == "PCM", **dict(a.model))
    cfg = TrainingConfig(max_updates=a.model_updates, seed=a.seed, logger=None, progress=False,
                        eval_every=max(1, a.model_updates // 4), patience=10**6, checkpoint_every=0)
    return WorldModelTrainer(model, dataset, cfg).fit()


def estimate(a: Args, kind: str, dataset, candidates: dict) -> dict[str, float]:
    if kind == "FQE":
        from torchrl_pcm.baselines.fqe import FQESettings, fqe_evaluate

        est = fqe_evaluate(dataset, candidates, gamma=a.gamma,
                           settings=FQESettings(n_steps=a.fqe_steps, target_update_interval=5, seed=a.seed))
    else:
        est = evaluate(world_model(a, kind, dataset), candidates, num_rollouts=a.rollouts,
                       max_steps=a.max_steps, gamma=a.gamma, seed=a.seed, initial_observations=dataset,
                       env_id=a.env_id, progress=False)
    return {n: e.value for n, e in est.items()}


def performance_gain(true_values: dict[str, float], selected: str) -> float:
    """(V_selected - mean V) / (max V - mean V), the paper's Table 1 measure."""
    v = np.array(list(true_values.values()))
    return float((true_values[selected] - v.mean()) / (v.max() - v.mean()))


def main(a: Args) -> dict:
    torch.set_num_threads(1)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dataset = get_dataset(a, out)
    if dataset.info.env_id and dataset.info.env_id != a.env_id:
        raise ValueError(f"the dataset is from {dataset.info.env_id}, not {a.env_id}: pass --env-id")
    print(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions", flush=True)
    paths = train_iql(a, dataset, out)
    candidates = {name: make_policy(str(p), a.env_id)[1] for name, p in paths.items()}

    estimates, timings = {}, {"iql_s": time.perf_counter() - t0}
    for kind in a.methods:
        t = time.perf_counter()
        estimates[kind] = estimate(a, kind, dataset, candidates)
        timings[f"{kind}_s"] = time.perf_counter() - t
    t = time.perf_counter()
    truth = {n: true_value(a.env_id, p, a.true_value_episodes, gamma=a.gamma, max_steps=a.max_steps,
                           seed=a.seed, name=n).value for n, p in candidates.items()}
    timings["true_values_s"] = time.perf_counter() - t

    selected = {"last epoch": list(candidates)[-1]}
    selected.update({kind: max(est, key=est.get) for kind, est in estimates.items()})
    gains = {k: performance_gain(truth, s) for k, s in selected.items()}
    lines = ["| checkpoint | true value | " + " | ".join(estimates) + " |", "|---|---|" + "---|" * len(estimates)]
    for n in candidates:
        lines.append(f"| {n} | {truth[n]:.1f} | " + " | ".join(f"{estimates[k][n]:.1f}" for k in estimates) + " |")
    lines += ["", "| selection rule | selected | true value | performance gain |", "|---|---|---|---|"]
    for k, s in selected.items():
        lines.append(f"| {k} | {s} | {truth[s]:.1f} | {gains[k]:.3f} |")
    table = "\n".join(lines)
    timings["total_s"] = time.perf_counter() - t0
    results = {"args": dataclasses.asdict(a), "true_values": truth, "estimates": estimates,
               "selected": selected, "performance_gain": gains, "timings_s": timings}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "table.md").write_text(table + "\n")
    print("\n" + table + f"\n\nresults: {out / 'results.json'} ({timings['total_s']:.0f} s)")
    return results


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(Args):
        if f.name in ("behaviour", "model"):
            continue
        if f.name == "methods":
            p.add_argument("--methods", nargs="+", default=list(f.default))
            continue
        kind = {int: int, float: float}.get(type(f.default), str)
        p.add_argument("--" + f.name.replace("_", "-"), type=kind, default=f.default)
    ns = vars(p.parse_args(argv))
    ns["methods"] = tuple(ns["methods"])
    return Args(**ns)


if __name__ == "__main__":
    main(parse_args())
