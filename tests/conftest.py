"""Shared fixtures. Tests use small, locally generated benchmarks and tiny configurations so that the suite
compiles few JAX functions and stays within the CI budget on 2 cores."""

import os

import pytest

# Keep generated benchmark caches out of the user's home during tests.
os.environ.setdefault("ULEE_DATA_DIR", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "data"))


@pytest.fixture(scope="session")
def small_benchmark():
    from ulee_core import benchmarks

    return benchmarks.load_benchmark("small-1m", num=4000, verbose=False)


@pytest.fixture(scope="session")
def trivial_benchmark():
    from ulee_core import benchmarks

    return benchmarks.load_benchmark("trivial-1m", num=4000, verbose=False)
