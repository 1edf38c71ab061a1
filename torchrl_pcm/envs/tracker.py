"""Track a PCM's encoder state along a *real* env's trajectory, as a TorchRL transform.

A PCM conditions on the trajectory so far. When a planner that imagines inside a
:class:`~torchrl_pcm.envs.PCMEnv` drives the real system (TorchRL's ``CEMPlanner`` /
``MPPIPlanner``), every plan must start from the encoder state of the real trajectory; this
transform keeps that state in the real env's tensordicts under ``("pcm", "hidden")`` /
``("pcm", "embedding")``, advancing it once per real step with the executed ``(s_t, a_t)``
(:meth:`ImaginedStep.observe <torchrl_pcm.envs.ImaginedStep.observe>`, the same action clamp as
an imagined step). The package's own :class:`~torchrl_pcm.CEMController` keeps this bookkeeping
itself and needs no transform.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_pcm.envs.step import ImaginedStep
from torchrl_pcm.keys import ACTION, EMBEDDING, HIDDEN, OBSERVATION
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["EncoderStateTracker"]


class EncoderStateTracker(Transform):
    """Writes the PCM encoder state of the real trajectory so far into a real env's tensordicts.

    At a reset (all rows, or the rows flagged by ``"_reset"``) the state is the model's
    episode-start state; after each step it is advanced with that step's observation and action.

    Args:
        model: the PCM whose encoder to run (PAM has no encoder state: a ``TypeError``).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_pcm.envs import make_env
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3,
        ...     hidden_size=16, encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> real = TransformedEnv(make_env("Hopper-v5"), EncoderStateTracker(model))
        >>> td = real.rollout(3)
        >>> td["pcm", "hidden"].shape, bool((td["next", "pcm", "hidden"] != td["pcm", "hidden"]).any())
        (torch.Size([3, 3, 8]), True)
    """

    def __init__(self, model: PolicyConditionedWorldModel):
        if not isinstance(model, PolicyConditionedWorldModel) or not model.policy_conditioned:
            raise TypeError(
                "EncoderStateTracker needs a policy-conditioned PolicyConditionedWorldModel (PCM); "
                f"got {type(model).__name__}" + ("" if not isinstance(model, PolicyConditionedWorldModel)
                                                 else " with policy_conditioned=False (PAM has no encoder state)")
            )
        if model.ensemble_size > 1:  # TorchRL's planners score a candidate once, not per member
            raise ValueError(
                f"EncoderStateTracker tracks one model, got an ensemble of {model.ensemble_size}: plan "
                "with torchrl_pcm.CEMController (it scores every candidate with every member), or "
                "track one member, model.select_members([k])")
        super().__init__(in_keys=[OBSERVATION, ACTION], out_keys=[HIDDEN, EMBEDDING])
        self.step_module = ImaginedStep(model.eval(), termination="none")

    @torch.no_grad()
    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase):
        fresh = self.step_module.model.initial_state(tensordict_reset.batch_size)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        old = None if tensordict is None else tensordict.get("pcm", None)
        if reset is not None and old is not None and HIDDEN[-1] in old.keys():
            fresh = fresh.where(reset.reshape(tensordict_reset.batch_size), old.select("hidden", "embedding"))
        tensordict_reset.set(HIDDEN, fresh.get("hidden"))
        tensordict_reset.set(EMBEDDING, fresh.get("embedding"))
        return tensordict_reset

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("pcm").select("hidden", "embedding")
        new = self.step_module.observe(state, tensordict.get(OBSERVATION).float(),
                                       tensordict.get(ACTION).float())
        next_tensordict.set(HIDDEN, new.get("hidden"))
        next_tensordict.set(EMBEDDING, new.get("embedding"))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        c = self.step_module.model.config
        batch = observation_spec.shape
        dev = observation_spec.device
        pcm = observation_spec.get("pcm", None) if "pcm" in observation_spec.keys() else None
        if pcm is None:
            pcm = Composite(shape=batch, device=dev)
            observation_spec["pcm"] = pcm
        pcm["hidden"] = Unbounded((*batch, c.encoder_layers, c.encoder_hidden_size), device=dev)
        pcm["embedding"] = Unbounded((*batch, c.embedding_size), device=dev)
        return observation_spec
