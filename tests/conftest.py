"""Shared fixtures. Tests use small, locally generated benchmarks and tiny configurations so that the suite
compiles few JAX functions and stays within the CI budget on 2 cores."""

import os

import pytest

# Keep generated benchmark caches out of the user's home during tests.
_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".pytest_cache")
os.environ.setdefault("ULEE_DATA_DIR", os.path.join(_CACHE, "data"))
# JAX's persistent compilation cache for the whole session, set before JAX is imported: the notebooks'
# kernels and the resume test's subprocesses inherit it and load what this process (or an earlier one)
# compiled instead of compiling the same functions again.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_CACHE, "jax"))
# Every program is cached, the small ones too: initialising a tiny ULEE state runs ~1,000 eager operations,
# each a separate ~10 ms compile, and after the per-module cache release below (or in a notebook kernel) they
# would all compile again (measured: a warm ULEE run 23.5 s with the 1 s threshold, 13.4 s with 0).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Tests compile far more than they run (a tiny ULEE run: 42 s compiling, 2 s running), so the test session
# compiles cheaply: LLVM's backend optimisation off (-25 % compile time on a tiny RL2 run) and XLA:CPU's loop
# emitters instead of its newer fusion emitters (a tiny RL2 chunk compiled in 7.3 s instead of 12.6 s, ULEE's in
# 19.3 s instead of 24.4 s; the compute runs ~25 % slower, the Markov-chain test 9 s -> 13 s; the whole suite
# faster by a fifth or more, docs/performance.md). The computations are the same; every comparison in the
# suite is between programs compiled alike or against a tolerance.
_TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
_user_flags = os.environ.get("XLA_FLAGS", "")  # a flag the user set keeps the user's value
_missing = [f for f in _TEST_XLA_FLAGS if f.split("=")[0] not in _user_flags]
os.environ["XLA_FLAGS"] = " ".join([_user_flags, *_missing]).strip()


# Test files, costliest first (measured, 2 workers): `make test` hands whole files to its workers in this order
# (--no-loadscope-reorder), so the long ones start first and the short ones fill in at the end. A file not
# listed runs after these.
_COSTLIEST_FIRST = (
    "test_baselines.py",
    "test_ulee.py",
    "test_fidelity.py",
    "test_pipeline.py",
    "test_inspection.py",
    "test_multidevice.py",
    "test_readme.py",
    "test_driver.py",
    "test_faults.py",
    "test_workflow.py",
    "test_shipped_checkpoints.py",
    "test_figure_data.py",
    "test_learner.py",
    "test_report.py",
    "test_agent_core.py",
    "test_evaluate.py",
    "test_envs.py",
    "test_rulesets.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_COSTLIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order within a file


@pytest.fixture(scope="session")
def small_benchmark():
    from ulee_core import envs as envs_lib

    return envs_lib.load_benchmark("small-1m", num=4000, verbose=False)


@pytest.fixture(scope="session")
def trivial_benchmark():
    from ulee_core import envs as envs_lib

    return envs_lib.load_benchmark("trivial-1m", num=4000, verbose=False)


TINY_STEPS = 4 * 64 * 2  # two batches of the tiny preset (4 environments x 64-step lifetimes)
# named variants a run can be asked for as `pretrained.run(name)`: (method, config overrides); the multi-device
# tests train the same ones on 2 devices (tests/multidevice_runs.py reads this table)
VARIANTS = {
    "ulee-sed": ("ulee", {"ulee.difficulty": "sed"}),
    "ulee-learning_progress": ("ulee", {"ulee.sampling": "learning_progress"}),
    "ulee-f_grid": ("ulee", {"goal_mapping": "f_grid"}),
    "diayn-f_grid": ("diayn", {"goal_mapping": "f_grid"}),
}


class PretrainedRuns:
    """Tiny pre-training run directories, each trained on first use (two batches, the tiny preset's config
    otherwise) and then shared by every test of the session: `pretrained.run("ulee")`. The directory is shared
    by the xdist workers too (test_baselines and test_multidevice both read the ulee and diayn runs and usually
    run on different workers): a file lock makes the first worker train a run and the other read it."""

    def __init__(self, root):
        self.root = root

    def run(self, method: str):
        import fcntl

        from ulee_core import driver

        out = self.root / method
        with open(self.root / f"{method}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if training raises
            if not (out / "done.json").exists():
                driver.train(self.config(method), out, progress=False, log=lambda *_: None)
        return out

    def config(self, name: str):
        """The tiny two-batch config of a method or a VARIANTS name; a fine-tuning method starts from this
        session's run of its source method (finetune_meta from ulee, finetune_diayn from diayn), trained first
        if need be."""
        return tiny_config(name, self.run)


def tiny_config(name: str, source_run=None):
    """The tiny two-batch config of a method or a VARIANTS name (source_run(method) -> the run directory a
    fine-tuning method starts from)."""
    from ulee_core import config, registry

    method, sets = VARIANTS.get(name, (name, {}))
    spec = registry.method(method)
    if spec.requires_init:
        sets = dict(sets, init_from=str(source_run(spec.init_from[0])))
    return config.preset(method, "tiny", total_steps=TINY_STEPS, **sets)


@pytest.fixture(scope="session")
def pretrained(tmp_path_factory):
    # under xdist every worker's base temp dir lies in one directory of this session (read from the
    # environment, not xdist's worker_id fixture, so that `pytest -p no:xdist` works too)
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "pretrained"
    root.mkdir(exist_ok=True)
    return PretrainedRuns(root)


def _check_tiny_ulee_run(cfg, out, metrics):
    """What every tiny two-batch ULEE run through the driver must show, whatever its ablation switches."""
    import jax
    import numpy as np

    from ulee_core import driver, training_results
    from ulee_core import networks as networks
    from ulee_core import runs as run_dirs

    learning = driver.learning_metrics(metrics)
    sometimes = [c for c in learning.columns if c in training_results.UNDEFINED_SOMETIMES]
    assert len(metrics) == 2 and np.all(np.isfinite(learning.drop(columns=sometimes).to_numpy()))
    assert not np.isinf(learning[sometimes].to_numpy()).any()  # undefined for a batch: NaN, never inf
    # batch 1 has no buffer mean to compare with; batch 2 has one whenever a goal falls in the part
    assert np.isnan(metrics["predictor/prior_constant_mse_in_band"].iloc[0])
    has_slice = cfg.ulee.predictor_holdout > 0
    assert ("predictor/slice_heldout_mse" in metrics) == has_slice
    if has_slice:  # every batch after the first push has held-out rows and training rows
        assert np.all(np.isfinite(metrics[["predictor/slice_heldout_mse", "predictor/slice_train_mse"]]))
    assert list(metrics.train_steps) == [4 * 64, 2 * 4 * 64]
    assert metrics.env_steps.iloc[0] == cfg.env_steps_per_batch
    in_bounds = metrics["curriculum/frac_goals_in_bounds"]  # the driver writes namespaced names
    assert ((in_bounds >= 0) & (in_bounds <= 1)).all()
    assert ("goal_search/loss" in metrics) == (cfg.ulee.goal_search == "adversarial")
    policy = run_dirs.load_state(out).state.policy
    assert networks.count_params(policy.params) == networks.count_params(
        networks.init_params(cfg.network, jax.random.key(0))["params"]
    )


@pytest.fixture(scope="session")
def check_tiny_ulee_run():
    return _check_tiny_ulee_run


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_functions():
    """Drop the big compiled programs after each test module: the suite compiles hundreds of them, and holding
    all at once grew the process until XLA crashed late in the suite (seen twice at ~110 tests: each compiled
    program holds memory maps, ~4,000 for a tiny ULEE chunk, against Linux's vm.max_map_count). Recompiles come
    back from the persistent compilation cache above."""
    yield
    import gc

    import jax

    from ulee_core import driver, evaluate

    evaluate.clear_caches()  # mu_eval sets and the episode runner's programs
    driver.clear_compiled()
    gc.collect()
    # The big programs (training chunks, episode runners: ~4,000 memory maps for a tiny ULEE chunk) went with
    # the caches above. JAX's own caches (thousands of small eager operations, ~3 maps each, which every
    # module would otherwise trace, lower and load again) are dropped only when the process nears the limit.
    if _memory_maps() > 0.4 * _MAX_MAP_COUNT:
        jax.clear_caches()
        gc.collect()


def _read_max_map_count() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except OSError:  # not Linux: no limit to watch, so release every module
        return 0


_MAX_MAP_COUNT = _read_max_map_count()


def _memory_maps() -> int:
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 1
