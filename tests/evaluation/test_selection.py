"""select(): ranking by model value on a model whose reward depends on the action."""

from __future__ import annotations

import json
import math

import pytest

from tests.evaluation.test_ope import constant_policy, known_model, starts
from torchrl_pcm.evaluation import SelectionResult, ValueEstimate, select


@pytest.fixture
def action_reward_model(monkeypatch):
    """Reward = sum of the action: a constant policy a gets sum_t gamma^t * 3a."""
    model = known_model(0.0)
    original = model.predict_step

    def predict_step(obs, action, *args, **kwargs):
        next_obs, _, state, term = original(obs, action, *args, **kwargs)
        return next_obs, action.sum(-1, keepdim=True), state, term

    monkeypatch.setattr(model, "predict_step", predict_step)
    return model


def test_ranking_order_and_values(action_reward_model):
    gamma, horizon = 0.9, 10
    pols = {"low": constant_policy(-0.5), "high": constant_policy(0.5), "mid": constant_policy(0.1)}
    res = select(action_reward_model, pols, num_rollouts=3, max_steps=horizon, gamma=gamma,
                 initial_observations=starts(), termination="none", progress=False)
    assert isinstance(res, SelectionResult)
    assert res.names == ["high", "mid", "low"] and res.best == "high"
    disc = sum(gamma ** t for t in range(horizon))
    for name, a in (("low", -0.5), ("high", 0.5), ("mid", 0.1)):
        assert res.estimates[name].value == pytest.approx(3 * a * disc, rel=1e-4)


def test_metrics_with_true_values_and_json(action_reward_model):
    pols = {"low": constant_policy(-0.5), "high": constant_policy(0.5), "mid": constant_policy(0.1)}
    truth = {"low": 0.0, "high": 10.0, "mid": 12.0}  # model ranks high first, truth says mid
    res = select(action_reward_model, pols, true_values=truth, num_rollouts=2, max_steps=5,
                 gamma=0.99, initial_observations=starts(), termination="none", progress=False,
                 n_resamples=50)
    m = res.metrics
    assert m["regret@1"] == pytest.approx((12.0 - 10.0) / 12.0)
    assert m["rank_correlation"] == pytest.approx(0.5)  # Spearman of ranks (1,2,3) vs (1,3,2)
    assert "absolute_error" in m
    d = json.loads(json.dumps(res.to_dict()))
    assert d["best"] == "high" and [r["name"] for r in d["ranking"]] == ["high", "mid", "low"]
    assert d["ranking"][0]["rank"] == 1 and d["ranking"][1]["true_value"] == 12.0
    assert d["metrics"]["regret@1"] == pytest.approx(m["regret@1"])
    table = res.table()
    assert table.splitlines()[0].startswith("| rank | policy | value")
    assert "| 1 | high |" in table and "regret@1" in table


def test_select_from_precomputed_estimates_and_errors():
    est = {n: ValueEstimate.from_returns(n, [v, v + 1], [v, v], [3, 3], 0.9)
           for n, v in (("a", 1.0), ("b", 5.0), ("c", 5.0))}
    res = select(est)
    assert res.names == ["b", "c", "a"]  # ties keep input order
    assert res.metrics is None and res.to_dict()["true_values"] is None
    with pytest.raises(KeyError, match="lacks"):
        select(est, true_values={"a": 1.0})
    res = select(est, true_values={"a": 0.0, "b": 1.0, "c": ValueEstimate.from_returns(
        "c", [2.0], [2.0], [1], 0.9)}, n_resamples=20)
    assert res.true_values["c"] == 2.0
    assert not math.isnan(res.metrics["absolute_error"])


def test_policies_with_nonfinite_rollouts_rank_last_with_a_warning():
    def est(name, value, bad=0):
        return ValueEstimate.from_returns(name, [value, value], [value, value], [5, 5], 0.99,
                                          num_nonfinite=bad)

    estimates = {"real": est("real", -3.0), "blown": est("blown", 0.0, bad=2), "good": est("good", -1.0)}
    with pytest.warns(UserWarning, match=r"\['blown'\].*ranked after"):
        res = select(estimates)
    assert res.names == ["good", "real", "blown"] and res.best == "good"
