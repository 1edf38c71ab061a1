"""Offline policy selection: rank candidate policies by their model-estimated value."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.metrics import summarize

__all__ = ["RANK_BY", "SelectionResult", "lower_bound", "select"]

RANK_BY = ("value", "lcb")


@dataclasses.dataclass
class SelectionResult:
    """Candidate policies ranked by estimated value (best first).

    Attributes:
        ranking: ``[(name, ValueEstimate), ...]`` sorted by the ``rank_by`` score, descending
            (ties keep the input order); policies whose rollouts hit a non-finite prediction
            come last.
        true_values: ``{name: true value}`` if given to :func:`select`.
        metrics: :func:`torchrl_pcm.metrics.summarize` of true values vs estimates
            (``regret@k``, ``rank_correlation`` (Spearman), ``absolute_error``, ...), if true
            values were given.
        rank_by: ``"value"`` or ``"lcb"`` (see :func:`select`).

    Examples:
        >>> est = {n: ValueEstimate.from_returns(n, [v], [v], [1], 0.99) for n, v in [("a", 1.0), ("b", 2.0)]}
        >>> res = select(est)
        >>> res.best, res.names
        ('b', ['b', 'a'])
    """

    ranking: list[tuple[str, ValueEstimate]]
    true_values: dict[str, float] | None = None
    metrics: dict[str, float] | None = None
    rank_by: str = "value"

    @property
    def best(self) -> str:
        """Name of the top-ranked policy."""
        return self.ranking[0][0]

    @property
    def names(self) -> list[str]:
        """Policy names, best first."""
        return [n for n, _ in self.ranking]

    @property
    def estimates(self) -> dict[str, ValueEstimate]:
        """``{name: ValueEstimate}``, best first."""
        return dict(self.ranking)

    def to_dict(self) -> dict:
        """A JSON-ready dict: ``best``, ``rank_by``, ``ranking`` (rank, name, estimate fields
        (the ensemble ones included), ``lcb``), ``true_values``, ``metrics`` (``nan`` becomes
        ``None``)."""
        ranking = []
        for rank, (name, est) in enumerate(self.ranking, 1):
            entry = {"rank": rank, **est.to_dict(), "name": name, "lcb": lower_bound(est)}
            if self.true_values is not None:
                entry["true_value"] = float(self.true_values[name])
            ranking.append(entry)
        metrics = None
        if self.metrics is not None:
            metrics = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                       for k, v in self.metrics.items()}
        return {
            "best": self.best,
            "rank_by": self.rank_by,
            "ranking": ranking,
            "true_values": None if self.true_values is None else dict(self.true_values),
            "metrics": metrics,
        }

    def table(self, digits: int = 2) -> str:
        """The ranking as a markdown table (plus a metrics line when true values are known).

        With an ensemble it adds the members' disagreement and the total (model + rollout)
        interval; ranked by ``"lcb"`` a line below says so.
        """
        from torchrl_pcm.reporting import confidence_label, interval

        estimates = [e for _, e in self.ranking]
        level = confidence_label(estimates)
        ensemble = any(e.member_values is not None for e in estimates)
        head = ["rank", "policy", "value", "stderr", f"{level} CI"]
        if ensemble:
            head += ["disagreement", f"{level} total"]
        head += ["mean length", "non-finite"]
        if self.true_values is not None:
            head.append("true value")
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        f = f"{{:.{digits}f}}"
        for rank, (name, e) in enumerate(self.ranking, 1):
            row = [str(rank), name, f.format(e.value), f.format(e.stderr), interval(e.ci_low, e.ci_high, digits)]
            if ensemble:
                row += ["-" if e.disagreement is None else f.format(e.disagreement),
                        interval(e.total_low, e.total_high, digits)]
            row += [f"{e.mean_length:.1f}", str(e.num_nonfinite)]
            if self.true_values is not None:
                row.append(f.format(self.true_values[name]))
            lines.append("| " + " | ".join(row) + " |")
        if self.rank_by == "lcb":
            lines.append("")
            lines.append("Ranked by the lower confidence bound: the total interval's low end, "
                         "else the CI's (a single model).")
        if self.metrics:
            shown = [k for k in self.metrics if not k.endswith("_std") and k != "num_policies"]
            parts = [f"{k} {self.metrics[k]:.3f}" for k in shown]
            lines.append("")
            lines.append("Metrics (normalised by the true range): " + ", ".join(parts))
        return "\n".join(lines)


def _finite_or(value: float, default: float = -math.inf) -> float:
    return value if math.isfinite(value) else default


def lower_bound(estimate: ValueEstimate) -> float:
    """The pessimistic score of ``rank_by="lcb"``: ``total_low`` (model error and rollout
    spread) when the estimate has an ensemble, else the rollout interval's ``ci_low``."""
    return estimate.interval()[0]


def _true_values(true_values: Mapping, names: Sequence[str]) -> dict[str, float]:
    if not isinstance(true_values, Mapping):
        raise TypeError(f"true_values must be a mapping name -> value, got {type(true_values).__name__}")
    missing = [n for n in names if n not in true_values]
    if missing:
        raise KeyError(f"true_values lacks policies {missing}; it has {sorted(map(str, true_values))}")
    out = {}
    for n in names:
        v = true_values[n]
        out[n] = float(v.value if isinstance(v, ValueEstimate) else v)
    return out


def select(
    model_or_env,
    policies: Mapping | None = None,
    true_values: Mapping | None = None,
    k: int | Sequence[int] = 1,
    n_resamples: int = 1000,
    rank_by: str = "value",
    **evaluate_kwargs,
) -> SelectionResult:
    """Rank candidate policies by model value and pick the best.

    Args:
        model_or_env: a world model or :class:`~torchrl_pcm.envs.PCMEnv` (the policies are
            evaluated with :func:`~torchrl_pcm.evaluation.evaluate`), or an already computed
            mapping ``{name: ValueEstimate}`` (then ``policies`` is not needed).
        policies: name -> policy module.
        true_values: optional ``{name: float or ValueEstimate}`` (e.g. from
            :func:`torchrl_pcm.data.true_value`) to report regret@k, Spearman rank correlation and
            normalised absolute error (needs >= 2 policies with distinct true values).
        k: ``k`` (or several) for regret@k.
        n_resamples: bootstrap resamples (over policies) for the metrics' std.
        rank_by: ``"value"`` (the estimate) or ``"lcb"``: the lower confidence bound
            (:func:`lower_bound`: ``total_low`` with an ensemble, else ``ci_low``), a
            pessimistic choice that passes over a high value the model is unsure of. With
            ``"lcb"`` the ``regret@k`` metrics are those of this ranking; the accuracy metrics
            still compare ``value``.
        **evaluate_kwargs: passed to :func:`~torchrl_pcm.evaluation.evaluate` (``num_rollouts``,
            ``max_steps``, ``gamma``, ``seed``, ``initial_observations``, ``env_id``, ...).

    Returns:
        A :class:`SelectionResult`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> candidates = {f"lin{i}": TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
        ...               for i in range(3)}
        >>> res = select(model, candidates, true_values={"lin0": 0.0, "lin1": 5.0, "lin2": 10.0},
        ...              initial_observations=torch.zeros(5, 3), num_rollouts=2, max_steps=10,
        ...              progress=False)
        >>> sorted(res.names) == sorted(candidates), 0.0 <= res.metrics["regret@1"] <= 1.0
        (True, True)

        Pessimistic selection passes over a high value with a wide interval:

        >>> est = {"safe": ValueEstimate.from_returns("safe", [4.0, 4.2], [0.0] * 2, [1] * 2, 0.99),
        ...        "wild": ValueEstimate.from_returns("wild", [0.0, 12.0], [0.0] * 2, [1] * 2, 0.99)}
        >>> select(est).best, select(est, rank_by="lcb").best
        ('wild', 'safe')
    """
    if rank_by not in RANK_BY:
        raise ValueError(f"rank_by must be one of {RANK_BY}, got {rank_by!r}")
    if isinstance(model_or_env, Mapping):
        estimates = dict(model_or_env)
        bad = [n for n, e in estimates.items() if not isinstance(e, ValueEstimate)]
        if bad:
            raise TypeError(f"estimates for {bad} are not ValueEstimate instances")
    else:
        from torchrl_pcm.evaluation.ope import evaluate

        if policies is None:
            raise TypeError("select(model_or_env, policies, ...) needs policies (name -> module)")
        estimates = evaluate(model_or_env, policies, **evaluate_kwargs)
    if not estimates:
        raise ValueError("no policies to select from")
    items = list(estimates.items())
    # a value cut short by a non-finite prediction is not comparable: such policies rank last
    flagged = [str(n) for n, e in items if e.num_nonfinite > 0 or not math.isfinite(e.value)]
    if flagged:
        warnings.warn(
            f"select: {flagged} had imagined rollouts stopped by non-finite model predictions "
            "(see the non-finite column); they are ranked after every other policy", stacklevel=2)
    score = (lambda e: e.value) if rank_by == "value" else lower_bound
    order = sorted(range(len(items)), key=lambda i: (str(items[i][0]) in flagged,
                                                     -_finite_or(score(items[i][1]))))
    ranking = [(str(items[i][0]), items[i][1]) for i in order]
    truth = metrics = None
    if true_values is not None:
        names = [n for n, _ in items]
        truth = _true_values(true_values, names)
        true = [truth[n] for n in names]
        metrics = summarize(true, [estimates[n].value for n in names], k=k, n_resamples=n_resamples)
        if rank_by == "lcb":
            # regret is about the policy picked: measure the lcb ranking's, not the value's
            picked = summarize(true, [score(estimates[n]) for n in names], k=k, n_resamples=n_resamples)
            metrics.update({key: v for key, v in picked.items() if key.startswith("regret@")})
    return SelectionResult(ranking=ranking, true_values=truth, metrics=metrics, rank_by=rank_by)
