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
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


@pytest.fixture(scope="session")
def small_benchmark():
    from ulee_core import benchmarks

    return benchmarks.load_benchmark("small-1m", num=4000, verbose=False)


@pytest.fixture(scope="session")
def trivial_benchmark():
    from ulee_core import benchmarks

    return benchmarks.load_benchmark("trivial-1m", num=4000, verbose=False)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_functions():
    """Drop every cached compiled function after each test module: the suite compiles hundreds of programs and
    holding all of them at once grew the process until XLA crashed late in the suite (seen twice at ~110
    tests). Recompiles come back from the persistent compilation cache above."""
    yield
    import gc

    import jax

    from ulee_core import driver, episodes, evaluate

    jax.clear_caches()
    episodes._advance_fn.cache_clear()
    episodes._reset_fn.cache_clear()
    evaluate._mu_eval.cache_clear()
    driver._CHUNK_FNS.clear()
    gc.collect()
