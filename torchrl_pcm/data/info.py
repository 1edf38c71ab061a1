"""DatasetInfo: the metadata that travels with a dataset (through collect, save and load)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

from tensordict import TensorDictBase

__all__ = ["DatasetInfo"]

#: Where :meth:`DatasetInfo.attach` stores the info (a JSON string, non-tensor data).
INFO_KEY = ("pcm", "info")


@dataclasses.dataclass
class DatasetInfo:
    """Metadata that travels with a dataset (kept through save/load).

    Attributes:
        env_id: the gymnasium id the data came from, if known.
        policy_names: name of each ``policy_id`` (index ``i`` names ``policy_id == i``).
        episodes_per_policy: episodes collected per policy, if collected by
            :func:`~torchrl_pcm.data.collect`.
        max_steps: the step limit used when collecting, if known.
        seed: the base seed of the collection, if known.
        source: where the data came from (``"collect"``, ``"training_run"``, ``"tensordict"``,
            ``"replay_buffer"``, ``"d4rl"``, ``"minari"``).
        extra: free-form JSON-serialisable details.

    Examples:
        >>> info = DatasetInfo(env_id="Hopper-v5", policy_names=["ppo"])
        >>> DatasetInfo.from_json(info.to_json()) == info
        True
    """

    env_id: str | None = None
    policy_names: list[str] = dataclasses.field(default_factory=list)
    episodes_per_policy: int | None = None
    max_steps: int | None = None
    seed: int | None = None
    source: str = "tensordict"
    extra: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> DatasetInfo:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DatasetInfo fields {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**dict(d))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, s: str) -> DatasetInfo:
        return cls.from_dict(json.loads(s))

    def attach(self, td: TensorDictBase) -> TensorDictBase:
        """Store this info inside ``td`` (as non-tensor data under ``("pcm", "info")``)."""
        td.set_non_tensor(INFO_KEY, self.to_json())
        return td

    @classmethod
    def from_tensordict(cls, td: TensorDictBase) -> DatasetInfo | None:
        """The info attached by :meth:`attach`, or ``None`` when there is none."""
        if INFO_KEY not in td.keys(include_nested=True):
            return None
        return cls.from_json(td.get_non_tensor(INFO_KEY))
