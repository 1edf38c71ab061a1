"""RL-Zoo run folders: ``ALGO/ENV_N/ENV.zip`` + ``ALGO/ENV_N/ENV/{config.yml, vecnormalize.pkl}``.

:func:`find_rl_zoo_run` finds a run's model, its ``config.yml`` (read with a safe YAML loader
that understands only RL-Zoo's ``OrderedDict`` tag and no other Python tag) and, when the config
asks for ``normalize``, its ``vecnormalize.pkl``; it turns the config's ``env_wrapper`` into what
the policy needs (``TimeFeatureWrapper`` -> a time feature) and refuses wrappers it cannot
reproduce.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from .time_feature import check_max_steps

__all__ = ["RLZooRun", "find_rl_zoo_run", "read_rl_zoo_config"]

_ORDERED_DICT_TAG = "tag:yaml.org,2002:python/object/apply:collections.OrderedDict"


@dataclasses.dataclass
class RLZooRun:
    """What a run folder holds.

    Attributes:
        model: the SB3 ``.zip``.
        config_path: its ``config.yml`` (``None`` if the folder has none).
        config: the parsed config (``{}`` without one).
        vecnormalize: the ``vecnormalize.pkl`` to apply, or ``None`` when the run does not
            normalise observations.
        time_feature: ``max_steps`` of a ``TimeFeatureWrapper``, or ``None``.
        algo: the algorithm folder's name (``ALGO`` in ``ALGO/ENV_N``), upper-cased.
    """

    model: Path
    config_path: Path | None
    config: dict
    vecnormalize: Path | None
    time_feature: int | None
    algo: str


def _loader():
    try:
        import yaml
    except ImportError as err:  # pragma: no cover - PyYAML is a dependency
        raise ImportError("reading RL-Zoo config.yml needs PyYAML: pip install pyyaml") from err

    class _ZooLoader(yaml.SafeLoader):
        """SafeLoader plus RL-Zoo's ``!!python/object/apply:collections.OrderedDict`` as a dict."""

    def ordered_dict(loader, node):
        args = loader.construct_sequence(node, deep=True)
        pairs = args[0] if args else []
        return {key: value for key, value in pairs}

    _ZooLoader.add_constructor(_ORDERED_DICT_TAG, ordered_dict)
    return yaml, _ZooLoader


def read_rl_zoo_config(path: str | os.PathLike) -> dict:
    """An RL-Zoo ``config.yml`` / ``args.yml`` as a plain dict, without running any Python tag.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "config.yml"
        >>> _ = p.write_text("!!python/object/apply:collections.OrderedDict\\n"
        ...                  "- - - normalize\\n    - true\\n  - - policy\\n    - MlpPolicy\\n")
        >>> read_rl_zoo_config(p)
        {'normalize': True, 'policy': 'MlpPolicy'}
    """
    yaml, loader = _loader()
    path = Path(path)
    try:
        config = yaml.load(path.read_text(), Loader=loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not a YAML file RL-Zoo writes (only plain values and its "
                         f"OrderedDict tag are read): {err}") from err
    if config is None:
        return {}
    if not isinstance(config, dict):
        raise ValueError(f"{path}: expected a mapping of hyper-parameters, got {type(config).__name__}")
    return config


def _wrappers(value, where: str) -> list[tuple[str, dict]]:
    if value is None:
        return []
    if isinstance(value, str):
        return [(value, {})]
    if isinstance(value, dict):
        out = []
        for name, kwargs in value.items():
            if kwargs is not None and not isinstance(kwargs, dict):
                raise ValueError(f"{where}: env_wrapper {name!r} has arguments {kwargs!r}, expected a mapping")
            out.append((str(name), dict(kwargs or {})))
        return out
    if isinstance(value, list):
        return [w for item in value for w in _wrappers(item, where)]
    raise ValueError(f"{where}: cannot read env_wrapper {value!r}")


def _time_feature(config: dict, where: str) -> int | None:
    if config.get("frame_stack"):
        raise ValueError(f"{where}: frame_stack={config['frame_stack']} (stacked observations) is not supported")
    max_steps = None
    for name, kwargs in _wrappers(config.get("env_wrapper"), where):
        if name.rsplit(".", 1)[-1] != "TimeFeatureWrapper":
            raise ValueError(
                f"{where}: env_wrapper {name} changes what the policy sees and cannot be reproduced "
                f"here (supported: TimeFeatureWrapper)"
            )
        if kwargs.get("test_mode"):
            raise ValueError(f"{where}: TimeFeatureWrapper(test_mode=True) is not supported")
        unknown = set(kwargs) - {"max_steps", "test_mode"}
        if unknown:
            raise ValueError(f"{where}: unknown TimeFeatureWrapper arguments {sorted(unknown)}")
        max_steps = check_max_steps(kwargs.get("max_steps", 1000), f"{where}: TimeFeatureWrapper")
    return max_steps


def _model_and_config_dir(run: Path) -> tuple[Path, Path]:
    zips = sorted(run.glob("*.zip"))
    if not zips and (run / "config.yml").is_file() and (run.parent / f"{run.name}.zip").is_file():
        return run.parent / f"{run.name}.zip", run  # given ALGO/ENV_N/ENV itself
    if not zips:
        raise FileNotFoundError(f"{run}: no SB3 .zip in this folder (expected an RL-Zoo run ALGO/ENV_N)")
    named = [z for z in zips if (run / z.stem / "config.yml").is_file()]
    if len(named) == 1:
        model = named[0]
    elif len(zips) == 1:
        model = zips[0]
    else:
        raise ValueError(
            f"{run}: several models {[z.name for z in zips]}; name the one to load (sb3:PATH.zip)"
        )
    return model, (run / model.stem if (run / model.stem).is_dir() else run)


def find_rl_zoo_run(path: str | os.PathLike) -> RLZooRun:
    """Locate the model, config and statistics of an RL-Zoo run folder, as RL-Zoo's ``enjoy``
    does: ``vecnormalize.pkl`` is applied when ``config.yml`` says ``normalize`` (or, without a
    config, when the file is there).

    Args:
        path: the run folder ``ALGO/ENV_N`` (or its ``ENV`` sub-folder).

    Raises:
        FileNotFoundError: no model, or ``normalize`` without a ``vecnormalize.pkl``.
        ValueError: several models, an unreadable config, or wrappers that cannot be reproduced.

    Examples:
        >>> run = find_rl_zoo_run("../shared/sb3-zoo/ppo/Swimmer-v3_1")  # doctest: +SKIP
        >>> run.model.name, run.vecnormalize is not None, run.time_feature  # doctest: +SKIP
        ('Swimmer-v3.zip', True, 1000)
    """
    run = Path(path)
    if not run.is_dir():
        raise FileNotFoundError(f"RL-Zoo run folder not found: {run}")
    model, config_dir = _model_and_config_dir(run)
    config_path = config_dir / "config.yml"
    config = read_rl_zoo_config(config_path) if config_path.is_file() else {}
    where = str(config_path if config_path.is_file() else run)
    stats = config_dir / "vecnormalize.pkl"
    normalize = bool(config.get("normalize", False)) if config_path.is_file() else stats.is_file()
    if normalize and not stats.is_file():
        raise FileNotFoundError(f"{where} asks for normalize but {stats} does not exist")
    return RLZooRun(
        model=model,
        config_path=config_path if config_path.is_file() else None,
        config=config,
        vecnormalize=stats if normalize else None,
        time_feature=_time_feature(config, where),
        algo=model.parent.parent.name.upper(),  # ALGO/ENV_N/ENV.zip
    )
