"""Imagined data in a TorchRL pipeline: Collector over a PCMEnv -> ReplayBuffer -> SACLoss.

``PCMEnv`` is an ordinary TorchRL environment, so the usual pieces plug into it unchanged. This
script is the skeleton of Dyna / MBPO-style training on model rollouts:

1. collect a behaviour dataset in the simulator (or ``--data``) and train a PCM (or ``--model``);
2. wrap the model in a ``PCMEnv`` with ``batch_size=[num_envs]``, starting from the dataset's
   episode starts (``--starts episode``) or from any dataset state (``--starts any``);
3. run a ``torchrl.collectors.Collector`` with a TorchRL SAC actor (``ProbabilisticActor``,
   TanhNormal) over the ``PCMEnv``: batches of ``[num_envs, T]`` imagined transitions;
4. check how the PCM's encoder state ``("pcm", "hidden")`` / ``("pcm", "embedding")`` travels
   through the collector, and how done / terminated / truncated are set;
5. fill a ``ReplayBuffer(LazyTensorStorage)`` with the imagined transitions and train
   ``torchrl.objectives.SACLoss`` on batches sampled from it.

Run from the repository root (a few minutes on 2 CPU cores)::

    python examples/imagined_data_pipeline.py
    python examples/imagined_data_pipeline.py --starts any --model runs/evaluate_checkpoints/pcm.pt \\
        --data runs/evaluate_checkpoints/data
    # seconds, for a smoke test:
    python examples/imagined_data_pipeline.py --episodes 2 --max-steps 50 --max-updates 20 \\
        --imagined-max-steps 15 --num-envs 8 --frames 320 --frames-per-batch 160 --sac-updates 2 --batch-size 32

Facts this relies on (see ``torchrl_pcm/envs/pcm_env.py``):

- the encoder state is declared in the env's ``observation_spec``, so TorchRL's ``step_mdp``
  copies it from ``("next", "pcm", ...)`` to the root at each step, like an observation;
- a ``Collector`` resets the env without a tensordict, so the env's own ``batch_size`` decides
  how many imagined rollouts run side by side (``evaluate`` and the planners instead use
  ``batch_size=()`` and pass the batch in the reset tensordict);
- ``truncated`` is set when ``"step_count"`` reaches ``max_steps`` (the imagined
  horizon), ``terminated`` by the task's termination rule (from the model's ``env_id``);
  ``done = terminated | truncated``. The collector resets finished rows to fresh starts with a
  fresh encoder state, and ``SACLoss`` bootstraps through truncations (it reads
  ``("next", "terminated")``, not ``done``), which is what a model-horizon cut needs.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import _args  # the examples' shared Args -> argparse helper (examples/_args.py)
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

import torchrl_pcm
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.policies import make_policy


@dataclasses.dataclass
class Args:
    env_id: str = _args.arg("Hopper-v5", "gymnasium task")
    behaviour: tuple[str, ...] = _args.arg(
        ("builtin:hopper_ars_010", "builtin:hopper_ars_100+gauss=0.3", "builtin:hopper_ars_300",
         "builtin:hopper_ars_160+eps=0.4", "random"),
        "policy specs that collect the offline data")
    data: str = _args.arg("", "load a saved TrajectoryDataset directory instead of collecting")
    model: str = _args.arg("", "load a saved world model (.pt) instead of training")
    episodes: int = _args.arg(5, "dataset episodes per behaviour policy")
    max_steps: int = _args.arg(1000, "dataset episode length limit")
    max_updates: int = _args.arg(500, "PCM training updates")
    starts: str = _args.arg("episode", "imagined rollouts start at dataset episode starts ('episode') "
                                 "or at any dataset state ('any', MBPO-style branching)")
    num_envs: int = _args.arg(64, "imagined rollouts side by side (the PCMEnv batch size)")
    imagined_max_steps: int = _args.arg(15, "imagined episode length: rows are truncated after this "
                                        "many steps (MBPO uses 1 to 15 on Hopper)",
                                        aliases=("--horizon",))
    frames: int = _args.arg(9600, "imagined transitions to collect in total")
    frames_per_batch: int = _args.arg(3200, "transitions per collector batch (a multiple of num_envs)")
    buffer_size: int = _args.arg(100_000, "replay buffer capacity")
    keep_hidden: bool = _args.arg(False, "also store the encoder state in the replay buffer")
    batch_size: int = _args.arg(256, "SAC batch size")
    sac_updates: int = _args.arg(50, "SAC updates per collector batch")
    out: str = _args.arg("runs/imagined_data_pipeline", "where data and model go")
    seed: int = _args.arg(0, "one seed for everything")
    # one thread: these networks are small, and extra threads on a busy machine slow torch down
    threads: int = _args.arg(1, "torch threads (0: torch's default)")
    progress: bool = _args.arg(False, "show progress bars")


def parse_args(argv=None) -> Args:
    return _args.parse_args(Args, __doc__.split("\n\n")[0], argv)


def main(a: Args) -> dict:
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.starts not in ("episode", "any"):
        raise ValueError(f"--starts must be 'episode' or 'any', got {a.starts!r}")
    if a.frames_per_batch % a.num_envs:
        raise ValueError(f"--frames-per-batch {a.frames_per_batch} must be a multiple of --num-envs {a.num_envs}")
    torch.manual_seed(a.seed)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    # 1. Dataset and world model (a loaded model carries its data's episode starts; --starts any
    # needs the dataset itself).
    dataset = None
    if a.data or not a.model:
        if a.data:
            dataset = TrajectoryDataset.load(a.data)
        else:
            behaviour = dict(make_policy(spec, a.env_id) for spec in a.behaviour)
            dataset = TrajectoryDataset(collect(a.env_id, behaviour, a.episodes, a.max_steps,
                                                seed=a.seed, progress=a.progress))
            dataset.save(out / "data", overwrite=True)
        print(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions")
    if a.model:
        model = torchrl_pcm.PolicyConditionedWorldModel.load(a.model)
    else:
        config = torchrl_pcm.TrainingConfig(max_updates=a.max_updates, seed=a.seed, logger=None,
                                           progress=a.progress)
        model = torchrl_pcm.train(dataset, config=config, hidden_size=128, encoder_hidden_size=64,
                                  embedding_size=16, decoder_hidden_size=128)
        model.save(out / "pcm.pt")
    if not model.policy_conditioned:
        raise ValueError("this example shows the PCM encoder state; got a PAM (policy_conditioned=False)")

    # 2. The imagined env. Episode starts are where the encoder's zero history is true; starting
    # at any dataset state (MBPO's branching) gives more diverse starts, but the encoder then
    # begins without the real history and needs a few imagined steps to identify the policy.
    if a.starts == "episode":
        pool = dataset.initial_observations if dataset is not None else model.initial_observations
    else:
        if dataset is None:
            raise ValueError("--starts any needs the dataset: pass --data (the model only keeps episode starts)")
        pool = dataset.data.get("observation")
    env = torchrl_pcm.PCMEnv(model, pool, max_steps=a.imagined_max_steps, seed=a.seed, batch_size=[a.num_envs])
    print(f"PCMEnv: batch {list(env.batch_size)}, {pool.shape[0]} possible starts, termination "
          f"'{env.termination}' ({env.env_id}), truncation after {a.imagined_max_steps} steps")

    # 3. A SAC actor and critic, exactly as for a real env: the actor reads only "observation",
    # so the ("pcm", ...) keys pass through it untouched.
    obs_dim, act_dim = model.obs_dim, model.act_dim
    spec = env.full_action_spec_unbatched["action"]
    actor_net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[256, 256]),
                              NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high}, return_log_prob=False,
    )
    qvalue = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[256, 256]),
                           in_keys=["observation", "action"])
    loss_fn = SACLoss(actor, qvalue, num_qvalue_nets=2)
    target_updater = SoftUpdate(loss_fn, eps=0.995)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=3e-4)

    # 4. The collector: one batch is [num_envs, frames_per_batch / num_envs] imagined steps.
    # (auto_register_policy_transforms=False: the actor is not recurrent, it needs no InitTracker.)
    collector = Collector(env, actor, frames_per_batch=a.frames_per_batch, total_frames=a.frames,
                          auto_register_policy_transforms=False)
    buffer = ReplayBuffer(storage=LazyTensorStorage(a.buffer_size), batch_size=a.batch_size)
    start_state = model.initial_state(())
    logs = {}
    for i, batch in enumerate(collector):
        hidden, next_hidden = batch["pcm", "hidden"], batch["next", "pcm", "hidden"]
        done = batch["next", "done"].squeeze(-1)
        # step_mdp moved ("next", "pcm", "hidden") to the root: inside an episode the next step's
        # state is this step's next state; after a done the row restarts from the episode-start state.
        carried = torch.equal(hidden[:, 1:][~done[:, :-1]], next_hidden[:, :-1][~done[:, :-1]])
        at_start = batch["step_count"].squeeze(-1) == 0
        fresh = torch.allclose(hidden[at_start], start_state["hidden"].expand_as(hidden[at_start]))
        moved = bool((next_hidden != hidden).any())
        terminated = int(batch["next", "terminated"].sum())
        truncated = int(batch["next", "truncated"].sum())
        consistent = torch.equal(batch["next", "done"],
                                 batch["next", "terminated"] | batch["next", "truncated"])
        print(f"batch {i}: {list(batch.shape)} transitions, ("
              f"'pcm', 'hidden') {list(hidden.shape[-2:])}: carried step to step {carried}, "
              f"reset rows start fresh {fresh}, changes {moved}; {terminated} terminated, "
              f"{truncated} truncated, done == terminated | truncated {consistent}; "
              f"mean imagined reward {batch['next', 'reward'].mean().item():.3f}")
        if not (carried and fresh and moved and consistent):
            raise RuntimeError("the PCM encoder state or the done flags did not travel as expected")

        # 5. Into the replay buffer, flat. The encoder state is only needed to resume an imagined
        # rollout (reset(..., set_state=True)); a non-recurrent SAC never reads it, and it is
        # layers * hidden floats per transition, so by default it stays out of the buffer.
        flat = batch.reshape(-1)
        if not a.keep_hidden:
            flat = flat.exclude(("pcm", "hidden"), ("pcm", "embedding"),
                                ("next", "pcm", "hidden"), ("next", "pcm", "embedding"))
        buffer.extend(flat)
        for _ in range(a.sac_updates):
            sample = buffer.sample()
            losses = loss_fn(sample)
            loss = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            target_updater.step()
            logs = {k: v.detach().item() for k, v in losses.items() if v.ndim == 0}
        collector.update_policy_weights_()  # the next imagined batch uses the updated actor
        if logs:
            print("  SAC " + ", ".join(f"{k} {v:.3f}" for k, v in logs.items()))
    collector.shutdown()

    sample = buffer.sample()
    print(f"\nreplay buffer: {len(buffer)} imagined transitions; a sampled batch:")
    for key in sorted(sample.keys(True, True), key=str):
        value = sample[key]
        print(f"  {str(key):40s} {str(list(value.shape)):14s} {value.dtype}")
    print(f"\ndone in {time.perf_counter() - t0:.0f} s")
    return {"buffer_size": len(buffer), "keys": [str(k) for k in sample.keys(True, True)],
            "losses": logs}


if __name__ == "__main__":
    main(parse_args())
