"""results' helpers against plain loops: reached curves and last-k means, the hierarchical bootstrap against a
two-level resampling loop, the results key of a frame by hand (fine-tuning included), episode matrices."""

import numpy as np
import pandas as pd
import pytest
import synthetic

from ulee_core import figures
from ulee_core import results as results


def test_results_helpers_against_plain_loops():
    rng = np.random.default_rng(5)
    success = rng.random((6, 9)) < 0.3
    np.testing.assert_allclose(
        results.reached_curve(success), [np.mean([r[: j + 1].any() for r in success]) for j in range(9)]
    )
    ret = rng.random((6, 9))
    np.testing.assert_allclose(results.last_k_mean(ret, 4), [r[-4:].mean() for r in ret])
    with pytest.raises(ValueError, match=r"k=10 must lie in \[1, 9\]"):
        results.last_k_mean(ret, 10)
    df = synthetic.results_table(seeds=(0,), methods=("ulee",), protocol="adaptation", E=30, N=3)
    per = results.per_env_last_k(df, 10, ["seed"])
    m = results.episodes_matrix(df)
    np.testing.assert_allclose(per.sort_values("env_index")["return"], m[:, -10:].mean(axis=1))


def _units(per_seed_rates, n=200, seed=0):
    """(seed, env_index) x [num, den] of 0/1 outcomes with the given per-seed success rates."""
    rng = np.random.default_rng(seed)
    rows = []
    for s, (pa, pb) in enumerate(per_seed_rates):
        a, b = rng.random(n) < pa, rng.random(n) < pb
        rows += [dict(seed=s, env_index=i, num=float(a[i]), den=float(b[i])) for i in range(n)]
    return pd.DataFrame(rows).set_index(["seed", "env_index"])


def test_the_hierarchical_bootstrap_matches_a_plain_two_level_resampling_loop():
    units = _units([(0.5, 0.25), (0.6, 0.2), (0.4, 0.25)], n=150)
    ratio, lo, hi = results.hierarchical_ratio_ci(units, resamples=4000, seed=1)
    assert ratio == pytest.approx(units.num.mean() / units.den.mean())
    rng = np.random.default_rng(7)  # the reference: draw seeds, then each drawn seed's environments, one by one
    groups = [g.to_numpy() for _, g in units.groupby(level="seed")]
    ref = []
    for _ in range(2000):
        num = den = 0.0
        for s in rng.integers(0, len(groups), len(groups)):
            g = groups[s][rng.integers(0, len(groups[s]), len(groups[s]))]
            num, den = num + g[:, 0].sum(), den + g[:, 1].sum()
        ref.append(num / den)
    assert lo == pytest.approx(np.quantile(ref, 0.025), abs=0.06) and hi == pytest.approx(
        np.quantile(ref, 0.975), abs=0.06
    )


def test_the_hierarchical_interval_widens_with_the_seed_spread_and_the_pooled_one_does_not():
    alike = _units([(0.5, 0.25)] * 3, n=400)
    apart = _units([(0.3, 0.25), (0.5, 0.25), (0.7, 0.25)], n=400)
    for units, wide in ((alike, False), (apart, True)):
        r, lo, hi = results.hierarchical_ratio_ci(units, resamples=4000)
        a, b = units.num.to_numpy(), units.den.to_numpy()
        pooled = [a[i].mean() / b[i].mean() for i in np.random.default_rng(0).integers(0, len(a), (2000, len(a)))]
        pooled_width = np.quantile(pooled, 0.975) - np.quantile(pooled, 0.025)
        assert lo < r < hi
        assert ((hi - lo) > 1.5 * pooled_width) == wide, (hi - lo, pooled_width)


def test_the_results_key_of_a_frame_by_hand():
    df = synthetic.results_table(seeds=(1,), methods=("random",))
    assert results.key_of(df) == "tiny/exploration/random_none_none_on-4rooms-small_seed1.parquet"
    ulee = synthetic.results_table(seeds=(2,), methods=("ulee",), steps=(512,))
    assert (
        results.key_of(ulee) == "tiny/exploration/ulee-adversarial-bounded_4rooms-small_f_counts_seed2_step512.parquet"
    )
    mg = ulee.assign(protocol="minigrid", eval_benchmark=np.where(ulee.env_index % 2, "Empty-8x8", "DoorKey-5x5"))
    assert results.key_of(mg) == "tiny/minigrid/ulee-adversarial-bounded_4rooms-small_f_counts_seed2_step512.parquet"
    with pytest.raises(results.SchemaError, match=r"one results file holds one seed, found \['0', '1'\]"):
        results.key_of(synthetic.results_table(seeds=(0, 1), methods=("random",)))


def test_a_finetuning_result_is_keyed_by_its_pretrained_checkpoint():
    """Fine-tuning from the 32- and from the 96-batch checkpoint of one ULEE run: two files, not one; files
    written before `init_steps` existed read as -1 (not recorded) where a pre-trained start was possible, else 0;
    Fig. 4 draws each run's longest recorded start."""
    ft = synthetic.results_table(seeds=(0,), methods=("ulee", "ppo"), steps=(0, 256)).assign(protocol="finetune")
    ulee = ft[(ft.method == "ulee") & (ft.train_steps == 256)]
    short, long = ulee.assign(init_steps=32 * 256), ulee.assign(init_steps=96 * 256)
    stem = "tiny/finetune/ulee-adversarial-bounded_4rooms-small_f_counts_seed0"
    assert (
        results.key_of(short) == f"{stem}_from8192_step256.parquet"
        and results.key_of(long) == f"{stem}_from24576_step256.parquet"
    )
    assert results.key_of(ulee.assign(init_steps=-1)) == f"{stem}_step256.parquet"  # a legacy file keeps its name
    raw = ft.drop(columns=["init_steps"])
    legacy = results.validate(raw)
    assert "init_steps" not in raw.columns  # the reader's frame is filled in, not the caller's
    assert set(legacy[legacy.method == "ulee"].init_steps) == {-1} and set(
        legacy[legacy.method == "ppo"].init_steps
    ) == {0}
    explore = results.validate(
        synthetic.results_table(seeds=(0,), methods=("ulee",), steps=(256,)).drop(columns=["init_steps"])
    )
    assert set(explore.init_steps) == {0}  # a pre-training run's own evaluation never starts from another run
    both = pd.concat([ft[ft.method == "ppo"], short, long, ulee.assign(init_steps=-1)], ignore_index=True)
    drawn = figures.select(both, "fig4_finetuning")
    assert (
        set(drawn[drawn.method == "ulee"].init_steps) == {96 * 256}
        and (drawn.method == "ppo").sum() == (ft.method == "ppo").sum()
    )
    assert "fine-tuned from its checkpoints of 24,576 steps" in figures.provenance(drawn)


def test_last_k_mean_takes_nested_lists_too():
    assert results.last_k_mean([[0.0, 1.0, 3.0], [2.0, 2.0, 4.0]], 2).tolist() == [2.0, 3.0]


def test_episodes_matrix_orders_shuffled_rows_and_last_k_refuses_zero():
    df = synthetic.results_table(seeds=(0,), methods=("ulee",), protocol="adaptation", E=30, N=4)
    shuffled = df.sample(frac=1.0, random_state=0)
    np.testing.assert_array_equal(results.episodes_matrix(shuffled), results.episodes_matrix(df))
    m = results.episodes_matrix(df)
    assert m[2, 5] == df[(df.env_index == 2) & (df.episode == 6)]["return"].item()
    with pytest.raises(ValueError, match=r"k=0 must lie in \[1, 30\]"):
        results.last_k_mean(m, 0)
