"""torchrl_pcm.distributed: Ray-sharded evaluate equals the single-process one, survives a
killed worker, and the CLI's --ray/--workers. Tests that need Ray skip when it is absent."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_pcm import evaluate
from torchrl_pcm.cli import build_parser, main
from torchrl_pcm.policies import make_policy
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT, ENV = 11, 3, "Hopper-v5"
# varied policies: deterministic, seeded noise of each kind, random, zero
SPECS = [
    "builtin:hopper_ars_040",
    "builtin:hopper_ars_300+gauss=0.2,seed=1",
    "zero",
    "random,seed=3",
    "builtin:hopper_ars_100+eps=0.3,seed=2",
    "builtin:hopper_ars_040+param=0.05,seed=4",
    "builtin:hopper_ars_160+gauss=0.1,seed=5",
]
OPE = dict(num_rollouts=4, max_steps=60)


def drifting_model(ensemble_size: int = 1) -> PolicyConditionedWorldModel:
    """An untrained Hopper-sized model whose small random steps tip the hopper over after
    20-80 steps, at a different step per policy and start (so rows finish unevenly)."""
    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(
        obs_dim=OBS, act_dim=ACT, hidden_size=16, num_layers=2, encoder_hidden_size=8,
        embedding_size=4, decoder_hidden_size=8, decoder_layers=2, ensemble_size=ensemble_size))
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=torch.zeros(OBS),
        delta_std=torch.full((OBS,), 0.03), reward_mean=torch.ones(1), reward_std=torch.full((1,), 0.5)))
    starts = torch.randn(16, OBS, generator=torch.Generator().manual_seed(0)) * 0.005
    starts[:, 0] += 1.25  # a standing hopper
    model.env_id, model.initial_observations = ENV, starts
    return model


def local(model, specs, **kwargs):
    return evaluate(model, dict(make_policy(s, ENV) for s in specs), progress=False, **OPE, **kwargs)


class KillOnce(TensorDictModuleBase):
    """A policy whose process kills itself (SIGKILL) the first time any process calls it: the
    marker file makes "first" hold across processes. Afterwards it is a constant policy."""

    in_keys, out_keys = ["observation"], ["action"]

    def __init__(self, marker: str, always: bool = False):
        super().__init__()
        self.marker, self.always = marker, always

    def forward(self, td):
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if self.always:
                os.kill(os.getpid(), signal.SIGKILL)
        else:
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
        td.set("action", torch.full((*td.batch_size, ACT), 0.1))
        return td


@pytest.fixture(scope="module")
def ray():
    """One local Ray instance for the module (its start-up takes seconds)."""
    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install torchrl-pcm[ray]")
    import logging

    # the workers unpickle this module's KillOnce, so they must import `tests`: Ray 2.10 does not
    # give them the driver's path when the driver is a pytest-xdist worker; its environment they get
    root, old = str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (root, old) if p)
    try:
        ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
        yield ray
        ray.shutdown()
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH")
        else:
            os.environ["PYTHONPATH"] = old


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "pcm.pt"
    drifting_model().save(path)
    return path


def test_two_workers_give_the_single_process_values(ray, model_file):
    from torchrl_pcm.distributed import evaluate_distributed

    model = drifting_model()
    est = evaluate_distributed(model_file, SPECS, workers=2, shard_size=3, progress=False, **OPE)
    names = [make_policy(s, ENV)[0] for s in SPECS]
    assert list(est) == names  # the caller's order, whatever order the shards finished in
    # the same batches (3 policies of 4 rollouts) give the same bits
    same_batches = local(model, SPECS, max_batch_size=3 * OPE["num_rollouts"])
    assert {n: e.to_dict() for n, e in est.items()} == {n: e.to_dict() for n, e in same_batches.items()}
    # one batch of every policy (evaluate's default) agrees up to float rounding
    one_batch = local(model, SPECS)
    for n in names:
        assert est[n].lengths == one_batch[n].lengths
        assert est[n].returns == pytest.approx(one_batch[n].returns, rel=1e-5, abs=1e-6)
    assert len({tuple(e.lengths) for e in est.values()}) > 3  # rows did finish unevenly


def test_support_distances_on_ray_are_evaluate_s(ray, model_file):
    from torchrl_pcm.distributed import evaluate_distributed
    from torchrl_pcm.evaluation import StateSupport

    g = torch.Generator().manual_seed(1)
    states = torch.randn(200, OBS, generator=g) * 0.05 + torch.tensor([1.25] + [0.0] * (OBS - 1))
    support = StateSupport(states, episodes=torch.arange(200) // 20)
    est = evaluate_distributed(model_file, SPECS[:4], workers=2, shard_size=2, progress=False, support=support, **OPE)
    same_batches = local(drifting_model(), SPECS[:4], max_batch_size=2 * OPE["num_rollouts"], support=support)
    distances = {n: e.support_distance for n, e in est.items()}
    assert distances == {n: e.support_distance for n, e in same_batches.items()}
    assert all(d is not None and d > 0 for d in distances.values())


def test_sampled_predictions_match_evaluate_with_the_same_batches(ray, model_file):
    from torchrl_pcm.distributed import evaluate_distributed

    est = evaluate_distributed(model_file, SPECS, workers=2, progress=False, sample=True, seed=3, **OPE)
    # the default shard is one policy here (7 policies, >= 16 shards wanted): batches of 4 rows
    ref = local(drifting_model(), SPECS, sample=True, seed=3, max_batch_size=OPE["num_rollouts"])
    assert {n: e.returns for n, e in est.items()} == {n: e.returns for n, e in ref.items()}


def test_default_shards_keep_an_ensembles_member_rollouts_in_evaluates_batches():
    from torchrl_pcm.shards import member_pass, policies_per_shard

    ensemble = drifting_model(ensemble_size=3)
    assert member_pass(ensemble, {}) == 3  # "mean", the default, with its member intervals
    assert member_pass(ensemble, {"member_sampling": "trajectory"}) == 1
    assert member_pass(ensemble, {"member_intervals": False}) == 1
    assert member_pass(drifting_model(), {}) == 1
    for n in range(1, 400, 7):
        for members in (1, 2, 3, 5):
            size = policies_per_shard(n, 10, {}, None, members)
            assert 1 <= size <= max(1, 1024 // 10)
            assert size <= members or size % members == 0, (n, members, size)
    assert policies_per_shard(112, 10, {}, None, 3) == 6  # 7 policies would batch its members 2, 2, 2, 1
    assert policies_per_shard(112, 10, {}, 7, 3) == 7  # the caller's own size is kept
    assert policies_per_shard(112, 10, {"max_batch_size": 70}, None, 3) == 7  # and the caller's batches


def test_an_ensembles_sampled_intervals_match_evaluate_with_the_same_batches(ray, tmp_path):
    """Default shards of an ensemble (mean steps and each member's own rollouts for the
    interval, sampled): every value and member value is evaluate's with the same batches."""
    from torchrl_pcm.distributed import evaluate_distributed

    ensemble = drifting_model(ensemble_size=2)
    ensemble.save(tmp_path / "ensemble.pt")
    specs = [f"random,seed={i}" for i in range(65)]  # 5 policies a shard before the rounding
    small = dict(num_rollouts=2, max_steps=20, sample=True, seed=1)
    est = evaluate_distributed(tmp_path / "ensemble.pt", specs, workers=2, progress=False, **small)
    ref = evaluate(ensemble, dict(make_policy(s, ENV) for s in specs), progress=False,
                   max_batch_size=4 * small["num_rollouts"], **small)  # 4 policies a shard
    assert all(e.member_values is not None for e in est.values())
    assert {n: e.to_dict() for n, e in est.items()} == {n: e.to_dict() for n, e in ref.items()}


def test_a_killed_worker_loses_no_result_and_counts_none_twice(ray, model_file, tmp_path, capsys):
    from torchrl_pcm.distributed import evaluate_distributed

    marker = tmp_path / "killed"
    torch.save(KillOnce(str(marker)), tmp_path / "killer.pt")
    specs = SPECS[:3] + [f"{tmp_path / 'killer.pt'}@killer"] + SPECS[3:]
    with pytest.warns(RuntimeWarning, match=r"a Ray worker died while evaluating shard 2/3 .*retry 1 of 3"):
        est = evaluate_distributed(model_file, specs, workers=2, shard_size=3, **OPE)
    assert marker.exists()  # the worker did die in the killer's first call
    bar = capsys.readouterr().err
    assert f"{len(specs)}/{len(specs)}" in bar and f"{len(specs) + 1}/{len(specs)}" not in bar
    # now the killer is a constant policy in this process too: the reference runs it unharmed
    ref = local(drifting_model(), specs, max_batch_size=3 * OPE["num_rollouts"])
    assert list(est) == list(ref)
    assert {n: e.returns for n, e in est.items()} == {n: e.returns for n, e in ref.items()}


def test_a_shard_that_keeps_killing_its_workers_raises(ray, model_file, tmp_path):
    from torchrl_pcm.distributed import evaluate_distributed

    torch.save(KillOnce(str(tmp_path / "killed"), always=True), tmp_path / "killer.pt")
    with pytest.warns(RuntimeWarning, match="retry 1 of 1"), \
            pytest.raises(RuntimeError, match=r"shard 1/1 .* lost its Ray worker 2 times"):
        evaluate_distributed(model_file, [f"{tmp_path / 'killer.pt'}@killer"], workers=1,
                             max_retries=1, progress=False, **OPE)


def test_a_worker_error_is_raised_as_raised(ray, model_file, tmp_path):
    from torchrl_pcm.distributed import evaluate_distributed

    with pytest.raises(FileNotFoundError, match="policy file not found"):
        evaluate_distributed(model_file, ["zero", str(tmp_path / "missing")], workers=2,
                             progress=False, **OPE)


def test_cli_select_and_evaluate_on_ray(ray, model_file, tmp_path, capsys):
    out = tmp_path / "select.json"
    args = ["select", "--model", str(model_file), "--ray", "local", "--workers", "2",
            "--num-rollouts", "4", "--max-steps", "60", "--quiet", "--json", str(out)]
    for spec in SPECS[:4]:
        args += ["--policy", spec]
    assert main(args) == 0
    printed = capsys.readouterr().out
    ranked = json.loads(out.read_text())
    ref = local(drifting_model(), SPECS[:4])
    best = max(ref, key=lambda n: ref[n].value)
    assert f"selected: {best}" in printed
    assert ranked["best"] == best


def test_cli_flags_parse():
    parser = build_parser()
    for command in ("evaluate", "select"):
        args = parser.parse_args([command, "--model", "m.pt", "--policy", "zero",
                                  "--ray", "ray://head:10001", "--workers", "8"])
        assert (args.ray, args.workers) == ("ray://head:10001", 8)
        args = parser.parse_args([command, "--model", "m.pt", "--policy", "zero"])
        assert (args.ray, args.workers) == (None, None)
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "--model", "m.pt", "--policy", "zero", "--ray", "local",
                           "--workers", "0"])


def test_cli_workers_need_ray(model_file, capsys):
    assert main(["evaluate", "--model", str(model_file), "--policy", "zero", "--workers", "2"]) == 2
    assert "--workers needs --ray" in capsys.readouterr().err


def test_without_ray_everything_else_imports_and_the_error_names_the_extra(model_file):
    """A fresh interpreter where ``import ray`` fails (ray installed or not)."""
    code = textwrap.dedent(f"""
        import sys
        sys.modules["ray"] = None  # import ray raises ImportError
        import torchrl_pcm, torchrl_pcm.distributed, torchrl_pcm.cli
        from torchrl_pcm.distributed import evaluate_distributed
        try:
            evaluate_distributed({str(model_file)!r}, ["zero"])
        except ImportError as err:
            print("ImportError:", err)
        sys.exit(torchrl_pcm.cli.main(["evaluate", "--model", {str(model_file)!r}, "--policy", "zero",
                                       "--ray", "local", "--quiet"]))
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "ImportError:" in done.stdout and "pip install torchrl-pcm[ray]" in done.stdout
    assert "torchrl-pcm evaluate: error: " in done.stderr and "pip install torchrl-pcm[ray]" in done.stderr


def test_the_callers_print_is_left_alone(ray):
    import builtins

    before = builtins.print
    from torchrl_pcm.distributed import _import_ray

    _import_ray()
    from ray.experimental import tqdm_ray

    tqdm_ray.instance()  # what Ray's driver calls when a worker's output arrives
    assert builtins.print is before
