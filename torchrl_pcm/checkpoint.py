"""The world model's file format: what a checkpoint holds, and how each format version is read.

Format 1 held single models; format 2 (ensembles) gives every weight a leading member dimension.
A format-1 file loads as a one-member model (:meth:`PolicyConditionedWorldModel.upgrade_state_dict
<torchrl_pcm.PolicyConditionedWorldModel.upgrade_state_dict>`). A diverged model's weights are
never written (:func:`check_finite_weights`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "check_finite_weights", "checkpoint_payload", "model_from_payload"]

CHECKPOINT_FORMAT = "torchrl-pcm/world-model"
#: 2 added ensembles (a leading member dimension on every weight); format-1 files still load
CHECKPOINT_VERSION = 2


def checkpoint_payload(model, state_dict: Mapping | None = None) -> dict:
    """Format tags, config, weights (``state_dict`` or the model's own), buffers, task and starts."""
    from torchrl_pcm import __version__

    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "package_version": __version__,
        "config": dataclasses.asdict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in (state_dict or model.state_dict()).items()},
        "env_id": model.env_id,
        "initial_observations": None if model.initial_observations is None
        else model.initial_observations.detach().cpu(),
    }


def model_from_payload(cls, payload: Mapping, source: str = "<dict>"):
    """A ``cls`` model rebuilt from :func:`checkpoint_payload` (or a trainer checkpoint holding one).

    Raises ``ValueError`` naming ``source`` for another kind of file, an unknown format version,
    or weights that do not fit the config.
    """
    from torchrl_pcm.model_config import WorldModelConfig

    if "model" in payload and isinstance(payload["model"], Mapping):  # a trainer checkpoint
        payload = payload["model"]
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{source} is not a torchrl-pcm world-model checkpoint "
            f"(format {payload.get('format')!r}, expected {CHECKPOINT_FORMAT!r})"
        )
    version = payload.get("format_version")
    if version not in (1, CHECKPOINT_VERSION):
        raise ValueError(
            f"{source} has checkpoint format version {version!r} "
            f"(written by torchrl-pcm {payload.get('package_version')}); this version reads "
            f"format versions 1 and {CHECKPOINT_VERSION}"
        )
    try:
        model = cls(WorldModelConfig(**payload["config"]))
        state_dict = payload["state_dict"]
        if version == 1:  # a single model: its weights gain the member dimension
            state_dict = model.upgrade_state_dict(state_dict)
        model.load_state_dict(state_dict)
        model.env_id = payload.get("env_id")
        model.initial_observations = payload.get("initial_observations")
    except (TypeError, KeyError, RuntimeError, ValueError) as err:
        raise ValueError(f"{source}: checkpoint does not match this model class: {err}") from err
    return model


def check_finite_weights(state_dict: Mapping, when: str = "") -> None:
    """Raise ``FloatingPointError`` naming the NaN/inf entries of ``state_dict`` (the observation
    bounds may be infinite: an unbounded state entry).

    Examples:
        >>> check_finite_weights({"w": torch.ones(2), "obs_high": torch.tensor([float("inf")])})
        >>> check_finite_weights({"w": torch.tensor([float("nan")])}, "update 3")
        Traceback (most recent call last):
        ...
        FloatingPointError: the model has non-finite values at update 3 in ['w']: a diverged model is never saved
    """
    bad = [k for k, v in state_dict.items() if v.is_floating_point()
           and not bool(torch.isfinite(v).all()) and k not in ("obs_low", "obs_high")]
    if bad:
        raise FloatingPointError(
            f"the model has non-finite values{' at ' + when if when else ''} in {bad[:5]}"
            f"{' ...' if len(bad) > 5 else ''}: a diverged model is never saved"
        )
