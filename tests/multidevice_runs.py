"""Subprocess of test_multidevice.py: tiny runs of several methods on 2 virtual CPU devices.

    python tests/multidevice_runs.py OUT_DIR NAME [NAME ...]

NAME: a method or a named variant of conftest.VARIANTS (the same config as the 1-device reference).

The device count must be set before JAX starts its backends, so this runs in its own process."""

import sys

import jax

jax.config.update("jax_num_cpu_devices", 2)

from conftest import tiny_config  # noqa: E402  (tests/ is this script's own folder, first on sys.path)

from ulee_core import driver  # noqa: E402  (after the device count)


def main(out: str, methods: list[str]) -> None:
    assert jax.device_count() == 2, jax.devices()
    for name in methods:
        driver.train(tiny_config(name), f"{out}/{name}", progress=False, log=lambda *_: None, devices=2)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
