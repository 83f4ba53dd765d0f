"""The offline ruleset generator against upstream outputs and the generator's specification."""

import numpy as np
import pytest

from ulee_core import benchmarks, rulesets
from ulee_core import envs as envs_lib

# Hash prefixes of upstream-script outputs (seed 42, the generate_benchmarks.sh flags), from the XLand-MiniGrid
# reference sheet §2.6: the current (de-duplicating) script at 10k and the pre-fix script at 3k.
UPSTREAM = [
    ("trivial-1m", 10_000, True, "9ef2ac7132c22f86"),
    ("small-1m", 10_000, True, "f0130fb2879fc7b0"),
    ("trivial-1m", 3_000, False, "8266d6d6532871ad"),
    ("small-1m", 3_000, False, "9a9f31bb521f06e2"),
]


@pytest.mark.parametrize("name,num,dedup,prefix", UPSTREAM)
def test_matches_upstream_hash(name, num, dedup, prefix):
    assert rulesets.array_hash(rulesets.generate(name, num=num, seed=42, dedup=dedup))[:16] == prefix


def test_hash_definition_is_sensitive():
    a = rulesets.generate("small-1m", num=50)
    b = {k: v.copy() for k, v in a.items()}
    b["init_tiles"][3, 0, 1] ^= 1
    assert rulesets.array_hash(a) != rulesets.array_hash(b)


def test_deterministic_and_seed_dependent():
    a, b = rulesets.generate("small-1m", num=500, seed=7), rulesets.generate("small-1m", num=500, seed=7)
    c = rulesets.generate("small-1m", num=500, seed=8)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["goals"], c["goals"])


def test_shapes_and_dtypes():
    t, s = rulesets.generate("trivial-1m", num=2000), rulesets.generate("small-1m", num=2000)
    assert {k: (v.shape, v.dtype) for k, v in t.items()} == {
        "goals": ((2000, 5), np.int32),
        "rules": ((2000, 1, 7), np.uint8),
        "init_tiles": ((2000, 5, 2), np.uint8),
        "num_rules": ((2000, 1), np.uint8),
    }
    assert s["rules"].shape == (2000, 4, 7) and s["init_tiles"].shape == (2000, 10, 2)


def test_ids_are_valid():
    s = rulesets.generate("small-1m", num=3000)
    sampled_goals = {1, 3, 4, 7, 8, 9, 10, 11, 12, 13, 14}
    assert set(np.unique(s["goals"][:, 0])) <= sampled_goals
    assert set(np.unique(s["rules"][:, :, 0])) <= set(range(12))
    # num_rules counts the non-empty rule rows
    assert np.array_equal((s["rules"][:, :, 0] != 0).sum(1), s["num_rules"][:, 0])
    tiles = s["init_tiles"].reshape(-1, 2)
    real = tiles[(tiles != 0).any(1)]
    objects = set(rulesets.NEAR_TILES_LHS) | {(1, 7)}
    assert {tuple(map(int, t)) for t in real} <= objects
    # padding is trailing: once a (0,0) slot appears, the rest of the row is padding
    pad = (s["init_tiles"] == 0).all(-1)
    assert np.all(np.diff(pad.astype(int), axis=1) >= 0)


def test_distribution_matches_spec():
    n = 20_000
    t, s = rulesets.generate("trivial-1m", num=n), rulesets.generate("small-1m", num=n)
    # goal classes are drawn uniformly among 11 (before any de-dup effect)
    for arr in (t, s):
        shares = np.array([np.mean(arr["goals"][:, 0] == g) for g in rulesets.GOAL_IDS])
        assert np.all(np.abs(shares - 1 / 11) < 0.01)
    # trivial: no rules, every ruleset has the goal objects plus exactly 3 distractors
    assert np.all(t["num_rules"] == 0) and np.all(t["rules"] == 0)
    n_obj = (t["init_tiles"] != 0).any(-1).sum(1)
    n_goal_tiles = np.where(np.isin(t["goals"][:, 0], [4, 7, 8, 9, 10]), 2, 1)
    assert np.array_equal(n_obj, n_goal_tiles + 3)
    # small: main chain of depth 1 pruned with p=0.3 plus 0-2 distractor rules. Expected share of rulesets with
    # k rules by a plain enumeration of the spec: main rules ~ one per goal tile kept (1 tile: Bern(0.7);
    # 2 tiles: Bin(2, 0.7)), distractors ~ Unif{0,1,2}.
    p_two = 5 / 11
    main = {0: (1 - p_two) * 0.3 + p_two * 0.09, 1: (1 - p_two) * 0.7 + p_two * 0.42, 2: p_two * 0.49}
    expected = {k: sum(main[m] / 3 for m in main for d in range(3) if m + d == k) for k in range(5)}
    counts = s["num_rules"][:, 0]
    for k, e in expected.items():
        assert abs(np.mean(counts == k) - e) < 0.015, (k, np.mean(counts == k), e)


def test_paper_data_keeps_duplicates_and_dedup_removes_them():
    t = rulesets.generate("trivial-1m", num=30_000)  # more rows than the 21,410 distinct encodings
    assert rulesets.summary(t)["distinct_goal_rules"] <= 21_410
    d = rulesets.generate("small-1m", num=3000, dedup=True)
    assert rulesets.summary(d)["distinct_goal_rules"] == 3000


def test_dedup_exhaustion_raises():
    with pytest.raises(rulesets.SpaceExhaustedError, match="21,410"):
        rulesets.generate("trivial-1m", num=21_411, dedup=True)


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="allowed values"):
        rulesets.generate("medium-1m")
    with pytest.raises(ValueError, match="prune_prob"):
        rulesets.GeneratorConfig(prune_prob=2.0)


def test_file_round_trip_through_xminigrid(tmp_path):
    from xminigrid.benchmarks import load_benchmark_from_path

    a = rulesets.generate("small-1m", num=300)
    path = rulesets.save(a, tmp_path / "small.pkl.bz2")
    bm = load_benchmark_from_path(str(path))
    assert bm.num_rulesets() == 300
    assert rulesets.array_hash({k: np.asarray(getattr(bm, k)) for k in a}) == rulesets.array_hash(a)
    assert not list(tmp_path.glob("*.tmp"))


def test_cli_generate(tmp_path):
    out = tmp_path / "t.pkl.bz2"
    assert rulesets.main(["generate", "trivial-1m", "--num", "3000", "--out", str(out)]) == 0
    assert rulesets.array_hash(rulesets._read(out))[:16] == "8266d6d6532871ad"
    assert rulesets.main(["generate", "trivial-1m", "--num", "30000", "--dedup", "--out", str(out)]) == 2


def test_official_file_is_preferred(tmp_path, monkeypatch, capsys):
    a = rulesets.generate("trivial-1m", num=100, seed=3)
    monkeypatch.setenv("XLAND_MINIGRID_DATA", str(tmp_path))
    rulesets.save(a, tmp_path / "trivial_1m_v2")
    got = rulesets.load_arrays("trivial-1m")
    assert "official" in capsys.readouterr().err
    assert rulesets.array_hash(got) == rulesets.array_hash(a)


def test_split_is_seeded_90_10(small_benchmark):
    train, test = envs_lib.split(small_benchmark, split_seed=142)
    train2, _ = envs_lib.split(small_benchmark, split_seed=142)
    train3, _ = envs_lib.split(small_benchmark, split_seed=143)
    assert train.num_rulesets() == 3600 and test.num_rulesets() == 400
    assert np.array_equal(np.asarray(train.goals), np.asarray(train2.goals))
    assert not np.array_equal(np.asarray(train.goals), np.asarray(train3.goals))
    # a permutation: together the two splits hold every row once
    both = np.concatenate([np.asarray(train.init_tiles), np.asarray(test.init_tiles)]).reshape(4000, -1)
    orig = np.asarray(small_benchmark.init_tiles).reshape(4000, -1)
    assert sorted(map(bytes, both)) == sorted(map(bytes, orig))


@pytest.mark.parametrize("damage", ["truncated", "flipped", "no digest"])
def test_a_damaged_benchmark_cache_is_named_set_aside_and_generated_again(tmp_path, monkeypatch, capsys, damage):
    monkeypatch.setenv("ULEE_DATA_DIR", str(tmp_path))
    first = rulesets.load_arrays("trivial-1m", num=300, verbose=False)
    path = rulesets.cache_path("trivial-1m", num=300)
    good = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "flipped":
        path.write_bytes(good[:100] + bytes([good[100] ^ 1]) + good[101:])
    else:
        rulesets.digest_path(path).unlink()
    again = rulesets.load_arrays("trivial-1m", num=300, verbose=False)
    said = capsys.readouterr().err
    assert str(path) in said and "generating it again" in said
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])  # deterministic: nothing lost
    assert path.read_bytes() == good  # the same file again, now with its digest
    assert len(list(tmp_path.glob("*.corrupt-*"))) == 1  # the bad one kept aside for inspection
    rulesets.load_arrays("trivial-1m", num=300, verbose=False)  # an intact cache reads quietly
    assert "generating" not in capsys.readouterr().err


def test_every_paper_benchmark_names_a_generated_distribution():
    # BenchmarkSpec.benchmark is a plain string in the bottom layer; a typo there would only fail at load time
    assert {spec.benchmark for spec in benchmarks.BENCHMARKS.values()} <= set(rulesets.PRESETS)
    assert set(rulesets.OFFICIAL_FILENAMES) == set(rulesets.PRESETS)
