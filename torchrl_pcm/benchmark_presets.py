"""Ready configurations of the benchmark runner (:mod:`torchrl_pcm.benchmark`), and how the
policy specs of a configuration become policies (bare names looked up in ``policy_dir``).

``torchrl-pcm benchmark --preset NAME`` and ``torchrl-pcm quickstart`` (the ``quickstart``
preset) start from these. Everything here is also importable from :mod:`torchrl_pcm.benchmark`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_pcm.policies import make_policy
from torchrl_pcm.policies.spec import parse_policy_spec

if TYPE_CHECKING:
    from torchrl_pcm.benchmark_config import BenchmarkConfig

__all__ = ["CPU_MODEL", "PRESETS", "make_policies", "preset", "resolve_spec"]

#: Model size used by the CPU presets (the paper's appendix sizes are the WorldModelConfig defaults).
CPU_MODEL = {"hidden_size": 128, "encoder_hidden_size": 64, "embedding_size": 16, "decoder_hidden_size": 128}

_HOPPER_ARS = dict(
    env_id="Hopper-v5",
    behaviour=("builtin:hopper_ars_010", "builtin:hopper_ars_100+gauss=0.3", "builtin:hopper_ars_300",
               "builtin:hopper_ars_160+eps=0.4", "random"),
    targets=("builtin:hopper_ars_040", "builtin:hopper_ars_100", "builtin:hopper_ars_160",
             "builtin:hopper_ars_300+gauss=0.2", "builtin:hopper_ars_010+gauss=0.3",
             "builtin:hopper_ars_100+eps=0.2"),
)

# held-out zoo policies (ppo, a2c_best) and unseen perturbations: the targets of the zoo presets,
# and of the replay presets (their data is an ARS run: no zoo policy is in it)
_HOPPER_ZOO_TARGETS = ("ppo", "a2c_best", "ppo+gauss=0.3", "ppo+eps=0.5", "sac+gauss=0.2",
                       "trpo+eps=0.3", "trpo+gauss=0.3", "a2c+eps=0.5")
_HALFCHEETAH_ZOO_TARGETS = ("ppo", "a2c_best", "ppo+gauss=0.3", "ppo+eps=0.5", "sac+gauss=0.2",
                            "sac+eps=0.3", "trpo+eps=0.5", "a2c+gauss=0.3")

# the budgets the zoo and replay presets are measured at (docs/benchmarks.md): at
# BenchmarkConfig's 600 updates the CPU-sized models are far from trained on this data
_ZOO_UPDATES, _REPLAY_UPDATES = 6000, 8000
# the zoo presets' PCM trains its dynamics alone for the first 60% of the updates (the encoder
# warm-up): on both zoo datasets it reached a lower behaviour-policy holdout error than 4,000
# updates without it at about the same CPU time (docs/benchmarks.md, "The encoder warm-up at
# today's defaults"); PAM has no encoder and ignores it
_ZOO_TRAINING = dict(max_updates=_ZOO_UPDATES, encoder_warmup=0.6)

#: name -> BenchmarkConfig settings; ``{zoo}`` in ``policy_dir`` is the shared zoo
#: (``$TORCHRL_PCM_ZOO``, else ``../shared/zoo`` beside the repository).
PRESETS: dict[str, dict] = {
    # the README's first command: the paper's model sizes, TrainingConfig's holdout schedule
    "quickstart": dict(
        _HOPPER_ARS, true_value_episodes=10, seeds=(0,), methods=("PCM", "PAM"), max_updates=3000,
        eval_every=200, patience=8, training_logs=True, model={}, out_dir="quickstart-out", progress=True,
    ),
    "hopper-builtin": dict(_HOPPER_ARS),
    "halfcheetah-builtin": dict(
        env_id="HalfCheetah-v5",
        behaviour=("builtin:halfcheetah_ars_005", "builtin:halfcheetah_ars_020+gauss=0.3",
                   "builtin:halfcheetah_ars_100", "builtin:halfcheetah_ars_050+eps=0.4", "random"),
        targets=("builtin:halfcheetah_ars_010", "builtin:halfcheetah_ars_020", "builtin:halfcheetah_ars_050",
                 "builtin:halfcheetah_ars_100+gauss=0.2", "builtin:halfcheetah_ars_005+gauss=0.3",
                 "builtin:halfcheetah_ars_020+eps=0.2"),
    ),
    "hopper-zoo": dict(
        env_id="Hopper-v5", policy_dir="{zoo}/Hopper-v5",
        behaviour=("a2c", "a2c+gauss=0.3", "sac", "sac+eps=0.5", "trpo", "trpo+gauss=0.6", "random"),
        targets=_HOPPER_ZOO_TARGETS, **_ZOO_TRAINING,
    ),
    "halfcheetah-zoo": dict(
        env_id="HalfCheetah-v5", policy_dir="{zoo}/HalfCheetah-v5",
        behaviour=("trpo", "trpo+gauss=0.5", "a2c", "a2c+eps=0.4", "sac", "sac+gauss=0.6", "random"),
        targets=_HALFCHEETAH_ZOO_TARGETS, **_ZOO_TRAINING,
    ),
    # data like D4RL's medium-replay: every rollout of one ARS training run (2560 Hopper episodes
    # of rising quality, about 410k transitions; HalfCheetah: every other iteration's 16
    # episodes, 320k transitions), about a minute of collection on one core each
    "hopper-replay": dict(
        env_id="Hopper-v5", policy_dir="{zoo}/Hopper-v5",
        behaviour=("replay:ars,iterations=160",), targets=_HOPPER_ZOO_TARGETS, max_updates=_REPLAY_UPDATES,
    ),
    "halfcheetah-replay": dict(
        env_id="HalfCheetah-v5", policy_dir="{zoo}/HalfCheetah-v5",
        behaviour=("replay:ars,iterations=40,record_every=2",), targets=_HALFCHEETAH_ZOO_TARGETS,
        max_updates=_REPLAY_UPDATES,
    ),
    # D4RL's own recipe: a SAC run's replay buffer (150k transitions, 150 episodes; about 35
    # minutes on one core), whose later policies run faster than linear ARS policies get to
    "halfcheetah-sac-replay": dict(
        env_id="HalfCheetah-v5", policy_dir="{zoo}/HalfCheetah-v5",
        behaviour=("replay:sac,steps=150000",), targets=_HALFCHEETAH_ZOO_TARGETS, max_updates=_REPLAY_UPDATES,
    ),
    # the same recipe on a terminating task: the early, falling policies make many short episodes
    "hopper-sac-replay": dict(
        env_id="Hopper-v5", policy_dir="{zoo}/Hopper-v5",
        behaviour=("replay:sac,steps=150000",), targets=_HOPPER_ZOO_TARGETS, max_updates=_REPLAY_UPDATES,
    ),
}


def _zoo_dir() -> Path:
    env = os.environ.get("TORCHRL_PCM_ZOO")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "zoo"


def preset(name: str, **overrides) -> BenchmarkConfig:
    """The configuration of preset ``name`` (see :data:`PRESETS`), with ``overrides`` applied.

    ``quickstart``: the README's job (Hopper ARS ladder, one seed, PCM and PAM at the paper's
    sizes, 3000 updates). ``hopper-builtin`` / ``halfcheetah-builtin``: the package's ARS
    ladders, three seeds, CPU-sized models. ``hopper-zoo`` / ``halfcheetah-zoo``: the shared
    zoo's policies, their perturbations and a random policy; targets are the held-out zoo
    policies (``ppo``, ``a2c_best``) and unseen perturbations. ``hopper-replay`` /
    ``halfcheetah-replay``: the zoo presets' targets, with data like D4RL's medium-replay sets:
    every rollout of one ARS training run (behaviour spec ``replay:ars,...``, see
    :func:`~torchrl_pcm.data.replay_run.collect_training_run`). ``halfcheetah-sac-replay``: the
    same targets, with the replay buffer of a 150k-step SAC run (``replay:sac,...``, see
    :func:`~torchrl_pcm.data.sac_run.collect_sac_run`); ``hopper-sac-replay``: the same on
    Hopper-v5, with the Hopper zoo targets. The zoo presets train 6,000 updates per model, a
    PCM's first 60% of them with the encoder warm-up (``encoder_warmup=0.6``), the replay
    presets 8,000 without it (the budgets docs/benchmarks.md measures them at), the built-in
    ladders :class:`~torchrl_pcm.benchmark.BenchmarkConfig`'s 600.

    Examples:
        >>> preset("hopper-builtin").targets[0]
        'builtin:hopper_ars_040'
        >>> preset("quickstart", max_updates=20).max_updates
        20
        >>> preset("hopper-zoo").max_updates, preset("hopper-builtin").max_updates
        (6000, 600)
        >>> zoo = preset("halfcheetah-zoo")
        >>> zoo.training_config("PCM", seed=0).warmup_updates, zoo.training_config("PAM", seed=0).warmup_updates
        (3600, 0)
    """
    from torchrl_pcm.benchmark_config import BenchmarkConfig  # which imports this module

    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; available: {sorted(PRESETS)}")
    settings = dict(PRESETS[name])
    if settings.get("policy_dir"):
        settings["policy_dir"] = settings["policy_dir"].format(zoo=_zoo_dir())
    return BenchmarkConfig(**{**settings, **overrides})


def resolve_spec(spec: str, policy_dir: str | None) -> str:
    """Prefix a bare SOURCE with ``policy_dir`` when ``policy_dir/SOURCE.json`` exists.

    Examples:
        >>> resolve_spec("random+gauss=0.1", "/nowhere")
        'random+gauss=0.1'
    """
    if policy_dir is None:
        return spec
    source, _, _ = parse_policy_spec(spec)
    bare = "/" not in source and ":" not in source and not source.startswith(("random", "zero"))
    if bare and (Path(policy_dir) / f"{source}.json").is_file():
        return str(Path(policy_dir) / spec)
    return spec


def make_policies(specs, env_id: str, policy_dir: str | None = None) -> dict:
    """``{name: module}`` for a list of specs; names must be unique.

    Examples:
        >>> sorted(make_policies(["zero", "random@r"], "Pendulum-v1"))
        ['r', 'zero']
    """
    out = {}
    for spec in specs:
        name, module = make_policy(resolve_spec(spec, policy_dir), env_id)
        if name in out:
            raise ValueError(f"two policy specs give the same name {name!r}; add @NAME to one of them")
        out[name] = module
    return out
