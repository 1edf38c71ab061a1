"""The estimates plot: every point says which policy it is, and the PNG is written."""

from __future__ import annotations

import math

import pytest

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.reporting import estimates_figure, plot_estimates

NAMES = ["hopper_ars_040", "hopper_ars_100", "hopper_ars_160", "hopper_ars_300+gauss=0.2"]
TRUTH = dict(zip(NAMES, [192.7, 277.4, 465.5, 446.7]))
PCM = dict(zip(NAMES, [103.7, 172.5, 171.7, 464.2]))
PAM = dict(zip(NAMES, [380.5, 172.0, 170.2, 454.8]))


def _estimates(values: dict[str, float]) -> dict[str, ValueEstimate]:
    return {n: ValueEstimate.from_returns(n, [v - 5, v + 5], [v, v], [10, 10], gamma=0.99)
            for n, v in values.items()}


def test_every_point_carries_its_policy_number_and_the_key_names_it():
    fig = estimates_figure(TRUTH, {"PCM": _estimates(PCM), "PAM": _estimates(PAM)}, title="t")
    ax, key_ax = fig.axes
    labels = [t.get_text() for t in ax.texts]
    # one number per point: each policy's number once for PCM and once for PAM
    assert sorted(labels) == sorted(str(i) for i in range(1, len(NAMES) + 1) for _ in range(2))
    # each label sits on its point: at the policy's true value and one model's estimate
    for t in ax.texts:
        name = NAMES[int(t.get_text()) - 1]
        x, y = t.xy
        assert x == pytest.approx(TRUTH[name]) and y in (pytest.approx(PCM[name]), pytest.approx(PAM[name]))
    # the key lists number, name, truth and both estimates on one line per policy
    key = "\n".join(t.get_text() for t in key_ax.texts).splitlines()
    assert "PCM" in key[0] and "PAM" in key[0]
    for i, name in enumerate(NAMES, start=1):
        row = next(line for line in key if line.split()[:2] == [str(i), name])
        assert f"{TRUTH[name]:.1f}" in row and f"{PCM[name]:.1f}" in row and f"{PAM[name]:.1f}" in row
    # the points of one policy are joined by a vertical line at its true value
    joins = [line for line in ax.lines if len(set(line.get_xdata())) == 1 and len(line.get_xdata()) == 2]
    assert sorted(line.get_xdata()[0] for line in joins) == sorted(TRUTH.values())
    assert ax.get_title() == "t"


def test_labels_of_clustered_points_do_not_overlap_and_point_at_their_own_point():
    # four policies within 4 of each other on the x axis, two estimates almost equal (seen in a
    # real quickstart run: the labels used to overlap each other and the neighbouring points)
    truth = dict(zip(NAMES, [92.6, 94.8, 93.6, 90.9]))
    pcm, pam = dict(zip(NAMES, [68.7, 78.5, 82.8, 68.5])), dict(zip(NAMES, [62.1, 62.1, 51.4, 43.2]))
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = estimates_figure(truth, {"PCM": _estimates(pcm), "PAM": _estimates(pam)})
    renderer = FigureCanvasAgg(fig).get_renderer()
    ax = fig.axes[0]
    labels = list(ax.texts)
    boxes = [t.get_window_extent(renderer) for t in labels]
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            assert not boxes[a].overlaps(boxes[b]), (labels[a].get_text(), labels[b].get_text())
    points = [ax.transData.transform(t.xy) for t in labels]
    for t, box, own in zip(labels, boxes, points):
        centre = ((box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2)
        dist = [math.dist(centre, p) for p in points]
        assert t.arrow_patch is not None or min(dist) >= math.dist(centre, own) - 1.0, t.get_text()


def test_plot_estimates_writes_a_png(tmp_path):
    out = plot_estimates(TRUTH, {"PCM": _estimates(PCM)}, tmp_path / "sub" / "estimates.png")
    assert out == tmp_path / "sub" / "estimates.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_non_finite_estimates_are_listed_but_not_drawn(tmp_path):
    values = dict(PCM, hopper_ars_040=math.nan)
    est = _estimates({n: v for n, v in values.items() if n != "hopper_ars_040"})
    est["hopper_ars_040"] = ValueEstimate.from_returns("hopper_ars_040", [math.nan], [math.nan], [3], gamma=0.99)
    fig = estimates_figure(TRUTH, {"PCM": est})
    assert "1" not in [t.get_text() for t in fig.axes[0].texts]
    assert "hopper_ars_040" in fig.axes[1].texts[0].get_text()
    plot_estimates(TRUTH, {"PCM": est}, tmp_path / "nan.png")
    assert (tmp_path / "nan.png").stat().st_size > 0


def test_a_missing_estimate_is_named():
    with pytest.raises(ValueError, match="hopper_ars_160"):
        plot_estimates(TRUTH, {"PCM": {n: e for n, e in _estimates(PCM).items() if n != "hopper_ars_160"}},
                       "unused.png")


def test_benchmark_table_sets_imagined_against_real_episode_lengths():
    from torchrl_pcm.reporting import benchmark_table

    truth = {n: {"value": v, "stderr": 0.5, "mean_length": L} for n, v, L in [("a", 1.0, 1000.0), ("b", 2.0, 40.0)]}
    def est(L1, L2):
        return {"a": {"value": 1.5, "stderr": 0.1, "mean_length": L1}, "b": {"value": 2.5, "stderr": 0.2, "mean_length": L2}}
    details = {"PCM": {0: est(300.0, 35.0), 1: est(500.0, 45.0)},
               "FQE": {0: est(0.0, 0.0), 1: est(0.0, 0.0)}}  # no rollouts: no lengths
    summary = {m: {k: {"mean": 0.5, "seed_std": 0.0, "bootstrap_std": 0.0}
                   for k in ("absolute_error", "rank_correlation", "regret@1")} for m in details}
    table = benchmark_table({"true_values": truth, "estimate_details": details, "summary": summary})
    assert "| policy | real episode length | PCM imagined length |" in table
    assert "| a | 1000 | 400 |" in table and "| b | 40 | 40 |" in table
    assert "FQE imagined" not in table


def test_an_estimate_far_off_the_scale_is_drawn_at_the_edge_and_listed_in_the_key():
    # a diverged FQE fit (seen on the Hopper replay data): 3e8 against true values of 190-470
    fqe = dict(PCM, hopper_ars_100=3.0e8, hopper_ars_160=-2.0e8)
    fig = estimates_figure(TRUTH, {"PCM": _estimates(PCM), "FQE": _estimates(fqe)})
    ax, key_ax = fig.axes
    low, high = ax.get_ylim()
    span = max(TRUTH.values()) - min(TRUTH.values())
    # the other points keep a readable scale: the axes end near the widened true-value range
    assert min(TRUTH.values()) - 1.5 * span < low and high < max(TRUTH.values()) + 1.5 * span
    # the off-scale points are carets at the edges, labelled with their policy's number
    carets = {line.get_marker(): line.get_ydata()[0] for line in ax.lines if line.get_marker() in (10, 11)}
    assert carets[10] == pytest.approx(max(TRUTH.values()) + span)
    assert carets[11] == pytest.approx(min(TRUTH.values()) - span)
    labels = {(t.get_text(), round(t.xy[1], 6)) for t in ax.texts}
    assert ("2", round(carets[10], 6)) in labels and ("3", round(carets[11], 6)) in labels
    assert "off the scale" in [t.get_text() for t in ax.get_legend().get_texts()][-1]
    key = key_ax.texts[0].get_text()
    assert "300000000.0" in key and "-200000000.0" in key
    # without off-scale estimates nothing changes: no caret, no legend entry for them
    plain = estimates_figure(TRUTH, {"PCM": _estimates(PCM)}).axes[0]
    assert not [line for line in plain.lines if line.get_marker() in (10, 11)]
    assert "off the scale" not in " ".join(t.get_text() for t in plain.get_legend().get_texts())
