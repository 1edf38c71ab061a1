"""The benchmarks' floor: one bare model step on plain tensors, with none of the env's rules.

Speed benchmarks compare the package's paths (``PCMEnv``, ``evaluate``, the CEM planner) against
this: the dynamics head and the encoder update only, no clamping, guard, termination or
TensorDict bookkeeping. It is a baseline, not a way to roll out a model (that is ``PCMEnv``).
"""

from __future__ import annotations


def bare_step(model, obs, action, state):
    """``(next_obs, reward, next_state)`` from the model's raw prediction (mean)."""
    pred = model.predict(obs, action, None if state is None else state["embedding"])
    next_obs = obs + pred.loc[..., : model.obs_dim] * model.delta_std + model.delta_mean
    reward = pred.loc[..., model.obs_dim:] * model.reward_std + model.reward_mean
    return next_obs, reward, model.advance(state, obs, action)
