"""The Difficulty Predictor's calibration results (ulee_core.calibration_results), their statistics against
hand-computed values and plain loops, and the reliability diagram drawn from them."""

import numpy as np
import pandas as pd
import pytest

from ulee_core import calibration_results as calibration_results
from ulee_core import figures
from ulee_core.results import SchemaError

KEY = dict(preset="cpu", method="ulee", ablation="adversarial+bounded", schedule="buffer10-epochs1-mb8-holdout5",
           benchmark="4rooms-trivial", goal_mapping="f_counts")  # fmt: skip


def _frame(d_hat, d_tilde, batch=8, seed=0, **key):
    bounds = dict(lower_bound=0.1, upper_bound=0.9)
    return calibration_results.frame(d_hat, d_tilde, batch=batch, train_steps=batch * 1000, **bounds,
                                     **{**KEY, **key}, seed=seed)  # fmt: skip


def test_stats_by_hand():
    d_hat = [0.05, 0.2, 0.4, 0.6, 0.95]
    d_tilde = [0.0, 0.2, 0.6, 0.6, 1.0]
    st = calibration_results.stats(d_hat, d_tilde, 0.1, 0.9)
    assert st["goals"] == 5 and st["in_band_goals"] == 3  # 0.2, 0.4, 0.6
    assert st["mse"] == pytest.approx((0.05**2 + 0 + 0.2**2 + 0 + 0.05**2) / 5)
    assert st["mae"] == pytest.approx((0.05 + 0 + 0.2 + 0 + 0.05) / 5)
    assert st["constant_mse"] == pytest.approx(np.var(d_tilde))
    assert st["in_band_mse"] == pytest.approx((0 + 0.04 + 0) / 3)
    # in band: x = 0.2, 0.4, 0.6 (mean 0.4), y = 0.2, 0.6, 0.6 (mean 0.4667): slope = 0.08 / 0.08 = 1.0
    assert st["in_band_slope"] == pytest.approx(((-0.2) * (-0.2667) + 0 + 0.2 * 0.1333) / 0.08, rel=1e-3)
    assert st["in_band_constant_mse"] == pytest.approx(np.var([0.2, 0.6, 0.6]))
    flat = calibration_results.stats(
        [0.3, 0.5, 0.7], [0.5, 0.5, 0.5], 0.1, 0.9
    )  # realised difficulty does not move with d_hat
    assert flat["in_band_slope"] == 0.0
    none = calibration_results.stats(
        [0.0, 1.0], [0.0, 1.0], 0.1, 0.9
    )  # nothing in band: the in-band numbers are absent
    assert none["in_band_goals"] == 0 and np.isnan(none["in_band_slope"]) and np.isnan(none["in_band_mse"])
    one = calibration_results.stats([0.5, 0.5], [0.0, 1.0], 0.1, 0.9)  # one distinct d_hat: no slope
    assert np.isnan(one["in_band_slope"])


def test_reliability_bins_match_a_plain_loop():
    rng = np.random.default_rng(0)
    d_hat, d_tilde = rng.uniform(0, 1, 200), rng.integers(0, 6, 200) / 5
    d_hat[:3] = [0.0, 1.0, 0.5]  # the edges: 0 in the first bin, 1 in the last (closed), 0.5 opens bin 3 of 5
    t = calibration_results.reliability(d_hat, d_tilde, bins=5)
    for i in range(5):
        lo, hi = i / 5, (i + 1) / 5
        inside = [(h, r) for h, r in zip(d_hat, d_tilde) if lo <= h < hi or (i == 4 and h == 1.0)]
        assert t.goals[i] == len(inside)
        assert t.mean_predicted[i] == pytest.approx(np.mean([h for h, _ in inside]))
        assert t.realised[i] == pytest.approx(np.mean([r for _, r in inside]))


def test_a_file_adds_checkpoints_and_refuses_another_run_or_bad_values(tmp_path):
    a = _frame([0.2, 0.5], [0.0, 1.0], batch=8)
    path = calibration_results.write(a, tmp_path, code_version="t", config={}, run_dir="r")
    assert (
        path
        == tmp_path
        / "cpu/calibration/ulee-adversarial-bounded_buffer10-epochs1-mb8-holdout5_4rooms-trivial_f_counts_seed0.parquet"
    )  # noqa: E501
    calibration_results.write(
        _frame([0.3, 0.6, 0.9], [0.2, 0.4, 1.0], batch=32), tmp_path, code_version="t", config={}, run_dir="r"
    )
    calibration_results.write(
        _frame([0.25, 0.5], [0.2, 1.0], batch=8), tmp_path, code_version="t", config={}, run_dir="r"
    )  # again
    df = calibration_results.read(path)
    assert df.groupby("batch").size().to_dict() == {8: 2, 32: 3}  # batch 8 replaced, not appended
    assert list(df[df.batch == 8].d_hat) == [0.25, 0.5]
    other = _frame([0.5], [0.5], batch=8, schedule="buffer10-epochs4-mb8")
    with pytest.raises(SchemaError, match="holds run"):
        calibration_results.write(other, tmp_path, code_version="t", config={}, run_dir="r", path=path)
    with pytest.raises(SchemaError, match="d_tilde"):
        _frame([0.5], [1.2])
    with pytest.raises(SchemaError, match="unknown preset"):
        _frame([0.5], [0.5], preset="gpu")
    assert len(calibration_results.load(tmp_path, "cpu", batch=32)) == 3


def test_the_reliability_diagram_draws_the_pooled_bins_of_every_checkpoint(tmp_path):
    rng = np.random.default_rng(1)
    goals = {}
    for seed in (0, 1):
        for batch in (8, 32):
            d_hat, d_tilde = rng.uniform(0, 1, 64), rng.integers(0, 6, 64) / 5
            goals[seed, batch] = (d_hat, d_tilde)
            calibration_results.write(
                _frame(d_hat, d_tilde, batch=batch, seed=seed), tmp_path, code_version="t", config={}, run_dir="r"
            )
    figures.style()
    fig = figures.render("predictor_calibration", tmp_path / "cpu")
    ax = fig.axes[0]
    lines = [ln for ln in ax.lines if ln.get_label().startswith("batch")]
    assert [ln.get_label().split(":")[0] for ln in lines] == ["batch 8", "batch 32"]
    for line, batch in zip(lines, (8, 32)):  # the drawn points are both seeds' goals pooled, bin by bin
        d_hat = np.concatenate([goals[s, batch][0] for s in (0, 1)])
        d_tilde = np.concatenate([goals[s, batch][1] for s in (0, 1)])
        t = calibration_results.reliability(d_hat, d_tilde, figures.CALIBRATION_BINS)
        t = t[t.goals > 0]
        np.testing.assert_allclose(line.get_xdata(), t.mean_predicted)
        np.testing.assert_allclose(line.get_ydata(), t.realised)
        assert "n = 2 seeds, 128 goals" in line.get_label()
        slope = calibration_results.stats(d_hat, d_tilde, 0.1, 0.9)["in_band_slope"]
        assert f"in-band slope {slope:.2f}" in line.get_label()
    counts = sorted(int(t.get_text()) for t in ax.texts if t.get_text().isdigit())
    assert sum(counts) == 2 * 128  # each bin's goals written beside its point, both checkpoints
    empty = figures.render("predictor_calibration", tmp_path / "none" / "cpu")
    assert "no calibration results yet" in " ".join(t.get_text() for t in empty.axes[0].texts)
    pd.testing.assert_frame_equal(
        figures.calibration_curves(calibration_results.load(tmp_path, "cpu"))
        .query("batch == 8")
        .reset_index(drop=True)[["goals"]],
        calibration_results.reliability(np.concatenate([goals[s, 8][0] for s in (0, 1)]), np.zeros(128), 10)[["goals"]],
    )


def test_the_band_is_closed_and_two_distinct_predictions_give_a_slope_by_hand():
    """d_hat exactly at LB and at UB is in band (both inclusive); two distinct in-band d_hat are enough for a
    least-squares slope, one is not (NaN)."""
    st = calibration_results.stats([0.1, 0.9, 0.95], [0.0, 0.4, 1.0], 0.1, 0.9)
    assert st["in_band_goals"] == 2
    assert st["in_band_slope"] == pytest.approx((0.4 - 0.0) / (0.9 - 0.1))  # the line through the two points
    assert st["in_band_mse"] == pytest.approx((0.1**2 + 0.5**2) / 2)
    assert np.isnan(calibration_results.stats([0.5, 0.5], [0.0, 1.0], 0.1, 0.9)["in_band_slope"])


def test_validation_orders_the_columns_and_refuses_any_missing_extra_or_out_of_range_column():
    good = _frame([0.2, 0.5], [0.0, 1.0])
    shuffled = good[list(reversed(good.columns))]
    assert list(calibration_results.validate(shuffled).columns) == list(calibration_results.COLUMNS)
    with pytest.raises(SchemaError, match=r"missing column\(s\) \['d_hat'\], unknown column\(s\) \[\]"):
        calibration_results.validate(good.drop(columns="d_hat"))
    with pytest.raises(SchemaError, match=r"missing column\(s\) \[\], unknown column\(s\) \['note'\]"):
        calibration_results.validate(good.assign(note="x"))
    with pytest.raises(SchemaError, match="column 'd_tilde' must lie in"):  # one bad value among good ones
        calibration_results.validate(good.assign(d_tilde=[0.5, 1.5]))
    two_seeds = pd.concat([good, _frame([0.3], [0.0], seed=1)])
    with pytest.raises(SchemaError, match=r"one calibration file holds one seed, found \['0', '1'\]"):
        calibration_results.key_of(two_seeds)


def test_the_summary_is_stats_per_run_and_checkpoint_by_hand():
    """One row per (run, checkpoint), checkpoints ascending, each the stats of its own goals with the file's
    bounds (a checkpoint of a single goal included); the reliability diagram's default is 10 bins."""
    late = _frame([0.05, 0.5, 0.7], [0.0, 0.2, 1.0], batch=32)
    early = _frame([0.3], [0.0], batch=8)
    s = calibration_results.summary(pd.concat([late, early]))
    assert s.batch.tolist() == [8, 32] and set(s.seed) == {0} and set(s.schedule) == {KEY["schedule"]}
    row = s.iloc[1]
    assert row.goals == 3 and row.in_band_goals == 2  # 0.5, 0.7 in [0.1, 0.9]; 0.05 below
    assert row.constant_mse == pytest.approx(np.var([0.0, 0.2, 1.0]))  # the realised d~'s variance, not d^'s
    assert row.in_band_slope == pytest.approx((1.0 - 0.2) / (0.7 - 0.5))
    assert s.iloc[0].goals == 1 and s.iloc[0].mse == pytest.approx(0.09)
    assert len(calibration_results.reliability([0.5], [0.5])) == 10


def test_the_reliability_bins_edges_by_hand_and_their_count_refused_below_one():
    one = calibration_results.reliability([0.2, 0.9], [0.0, 1.0], bins=1)  # one bin: every goal
    assert one.goals.tolist() == [2] and one.realised.tolist() == [0.5]
    four = calibration_results.reliability([0.2], [0.0], bins=4)
    assert four.lo.tolist() == [0.0, 0.25, 0.5, 0.75] and four.hi.tolist() == [0.25, 0.5, 0.75, 1.0]
    with pytest.raises(ValueError, match="bins=0; allowed values: >= 1"):
        calibration_results.reliability([0.2], [0.0], bins=0)
