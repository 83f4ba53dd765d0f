"""Subprocess of test_multidevice.py: tiny runs of several methods on 2 virtual CPU devices.

    python tests/multidevice_runs.py OUT_DIR METHOD [METHOD ...]

The device count must be set before JAX starts its backends, so this runs in its own process."""

import sys

import jax

jax.config.update("jax_num_cpu_devices", 2)

from ulee_core import config, driver  # noqa: E402  (after the device count)

TINY_STEPS = 4 * 64 * 2  # conftest.TINY_STEPS: the runs the 1-device references train


def main(out: str, methods: list[str]) -> None:
    assert jax.device_count() == 2, jax.devices()
    for method in methods:
        cfg = config.preset(method, "tiny", total_steps=TINY_STEPS)
        driver.train(cfg, f"{out}/{method}", progress=False, log=lambda *_: None, devices=2)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
