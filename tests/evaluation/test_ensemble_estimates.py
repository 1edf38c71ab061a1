"""The ensemble fields of ValueEstimate (member values, epistemic and total intervals), checked
against independent computations, and pessimistic selection (rank_by="lcb") through the API and
the command line."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from torchrl_pcm.evaluation import ValueEstimate, select
from torchrl_pcm.evaluation.selection import RANK_BY
from torchrl_pcm.reporting import value_table

ENSEMBLE_FIELDS = ("member_values", "disagreement", "epistemic_low", "epistemic_high", "total_low", "total_high")


def ensemble(name, returns, members, confidence=0.95):
    return ValueEstimate.from_returns(name, returns, [0.0] * len(returns), [4] * len(returns), 0.99,
                                      confidence=confidence, members=members)


def test_bounds_match_a_hand_computation_with_student_t():
    # 3 members with unequal rollout counts: the epistemic centre (mean of member means) then
    # differs from value (mean over rollouts), which the total interval is centred on
    returns = [1.0, 2.0, 6.0, 3.0, 4.0, 5.0, 0.5]
    members = [0, 0, 1, 1, 2, 2, 2]
    est = ensemble("pi", returns, members, confidence=0.9)
    per = [np.mean([1.0, 2.0]), np.mean([6.0, 3.0]), np.mean([4.0, 5.0, 0.5])]
    assert est.member_values == pytest.approx(per)
    sd = float(np.std(per, ddof=1))
    t = stats.t.ppf(0.95, df=2)
    stderr = np.std(returns, ddof=1) / math.sqrt(len(returns))
    assert est.value == pytest.approx(np.mean(returns)) and est.stderr == pytest.approx(stderr)
    assert est.disagreement == pytest.approx(sd)
    half = t * sd * math.sqrt(1 + 1 / 3)
    assert (est.epistemic_low, est.epistemic_high) == pytest.approx((np.mean(per) - half, np.mean(per) + half))
    total = t * math.sqrt(sd**2 * (1 + 1 / 3) + stderr**2)
    assert (est.total_low, est.total_high) == pytest.approx((est.value - total, est.value + total))
    assert est.confidence == 0.9


def test_member_values_follow_member_ids_not_rollout_order():
    rng = np.random.default_rng(0)
    returns = rng.normal(size=12)
    members = rng.permutation(np.repeat([0, 1, 2, 3], 3))
    est = ensemble("pi", returns.tolist(), members.tolist())
    assert est.member_values == pytest.approx([returns[members == k].mean() for k in range(4)])
    assert est.value == pytest.approx(returns.mean())


@pytest.mark.parametrize("members", [None, [0, 0, 0], [3, 3, 3]])
def test_single_model_leaves_the_ensemble_fields_none(members):
    est = ensemble("pi", [1.0, 2.0, 4.0], members)
    assert all(getattr(est, f) is None for f in ENSEMBLE_FIELDS)
    assert est.ci_low <= est.value <= est.ci_high and est.confidence == 0.95


def test_members_must_be_one_int_per_rollout():
    with pytest.raises(ValueError, match="one int per rollout"):
        ensemble("pi", [1.0, 2.0, 3.0], [0, 1])
    with pytest.raises(ValueError, match="one int per rollout"):
        ensemble("pi", [1.0, 2.0], [0.0, 1.0])


@pytest.mark.parametrize("members", [None, [0, 0, 1, 1]])
def test_to_dict_round_trips_through_json(members):
    est = ensemble("pi", [1.0, 2.0, 4.0, 5.0], members)
    d = json.loads(json.dumps(est.to_dict()))
    assert set(ENSEMBLE_FIELDS) | {"confidence"} <= set(d)
    assert ValueEstimate(**{k: v for k, v in d.items() if k != "mean_length"}) == est


def test_benchmark_reads_results_with_and_without_the_new_keys(tmp_path):
    from torchrl_pcm import benchmark_store
    from torchrl_pcm.reporting import write_json

    single, ens = ensemble("a", [1.0, 2.0], None), ensemble("b", [1.0, 2.0, 4.0, 5.0], [0, 0, 1, 1])
    for est in (single, ens):
        path = write_json(tmp_path / f"{est.name}.json", est.to_dict())
        assert benchmark_store.estimate_from_dict(json.loads(path.read_text())) == est
    old = {k: v for k, v in single.to_dict().items() if k not in ENSEMBLE_FIELDS + ("confidence",)}
    assert benchmark_store.estimate_from_dict(old) == single  # an old results.json
    broken = dataclasses.replace(ens, total_low=math.nan)  # null is nan again inside an ensemble
    back = benchmark_store.estimate_from_dict(json.loads(write_json(tmp_path / "n.json", broken.to_dict()).read_text()))
    assert math.isnan(back.total_low) and back.member_values == ens.member_values


def wide_and_narrow():
    """'wild' has the higher value but its two members disagree; 'steady''s agree."""
    return {"wild": ensemble("wild", [10.0, 10.0, 0.0, 0.0], [0, 0, 1, 1]),
            "steady": ensemble("steady", [4.0, 4.1, 4.0, 4.1], [0, 0, 1, 1]),
            "single": ensemble("single", [3.0, 3.2], None)}


def test_lcb_ranking_passes_over_a_high_value_with_a_wide_interval():
    est = wide_and_narrow()
    assert est["wild"].value > est["steady"].value > est["single"].value
    assert est["wild"].total_low < est["single"].ci_low < est["steady"].total_low
    assert select(est).names == ["wild", "steady", "single"]
    res = select(est, rank_by="lcb")
    assert res.names == ["steady", "single", "wild"] and res.rank_by == "lcb"
    d = json.loads(json.dumps(res.to_dict()))
    assert d["rank_by"] == "lcb" and [e["lcb"] for e in d["ranking"]] == [
        est["steady"].total_low, est["single"].ci_low, est["wild"].total_low]
    assert d["ranking"][0]["disagreement"] == pytest.approx(0.0) and d["ranking"][1]["total_low"] is None


def test_lcb_regret_is_of_the_policy_picked():
    est = wide_and_narrow()
    truth = {"wild": 0.0, "steady": 4.0, "single": 3.0}
    assert select(est, true_values=truth, n_resamples=20).metrics["regret@1"] == 1.0
    res = select(est, true_values=truth, n_resamples=20, rank_by="lcb")
    assert res.metrics["regret@1"] == 0.0
    # accuracy still compares the values: |5-0| + |4.05-4| + |3.1-3| over the true range 4, / 3
    assert res.metrics["absolute_error"] == pytest.approx((5.0 + 0.05 + 0.1) / 4.0 / 3.0)


def test_nonfinite_policies_rank_last_under_lcb_too():
    est = wide_and_narrow()
    est["blown"] = ValueEstimate.from_returns("blown", [50.0, 50.0], [0.0] * 2, [2, 2], 0.99, num_nonfinite=1)
    with pytest.warns(UserWarning, match="blown"):
        assert select(est, rank_by="lcb").names[-1] == "blown"


def test_invalid_rank_by_names_the_allowed_ones():
    with pytest.raises(ValueError, match=r"rank_by must be one of \('value', 'lcb'\)"):
        select(wide_and_narrow(), rank_by="ucb")


def test_tables_show_the_ensemble_columns_only_with_an_ensemble():
    est = wide_and_narrow()
    table = select(est, rank_by="lcb").table()
    head = table.splitlines()[0]
    assert "| disagreement | 95% total |" in head and "Ranked by the lower confidence bound" in table
    assert "| 2 | single | 3.10 |" in table and " - | - |" in table.splitlines()[3]
    plain = select({"single": est["single"]}).table()
    assert "disagreement" not in plain and "total" not in plain
    low = {"e": ensemble("e", [1.0, 2.0, 4.0, 5.0], [0, 0, 1, 1], confidence=0.9)}
    assert "| 90% CI | disagreement | 90% total |" in select(low).table()
    assert "90% epistemic | 90% total" in value_table(low)
    assert "epistemic" not in value_table({"single": est["single"]})


def test_cli_select_rank_by(monkeypatch, tmp_path, capsys):
    from torchrl_pcm.cli import build_parser, main, ope_commands
    from torchrl_pcm.evaluation import ope

    parser = build_parser()
    base = ["select", "--model", "m.pt", "--policy", "zero"]
    assert parser.parse_args(base).rank_by == "value"
    assert parser.parse_args([*base, "--rank-by", "lcb"]).rank_by == "lcb"
    sub = next(a for a in parser._actions if a.dest == "command").choices["select"]
    assert tuple(next(a for a in sub._actions if a.dest == "rank_by").choices) == RANK_BY
    assert main([*base, "--rank-by", "ucb"]) == 2
    assert "invalid choice: 'ucb'" in capsys.readouterr().err

    # the command itself, on precomputed estimates: no model file, no rollouts
    est = wide_and_narrow()
    monkeypatch.setattr(ope_commands, "_model_and_policies", lambda args: (None, "Hopper-v5", dict.fromkeys(est)))
    monkeypatch.setattr(ope_commands, "_ope_kwargs", lambda args, model, env_id: {})
    monkeypatch.setattr(ope, "evaluate", lambda model, policies, **kwargs: est)
    out = tmp_path / "sel.json"
    assert main([*base, "--rank-by", "lcb", "--json", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "selected: steady" in printed and "disagreement" in printed
    payload = json.loads(out.read_text())
    assert payload["rank_by"] == "lcb" and payload["best"] == "steady"
    assert {"member_values", "disagreement", "total_low", "total_high", "lcb"} <= set(payload["ranking"][0])
