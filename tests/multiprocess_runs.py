"""Subprocess of test_multidevice.py: one of P jax.distributed processes (127.0.0.1, one CPU device each, gloo
collectives) training tiny runs one after another, each over all P processes' devices.

    python tests/multiprocess_runs.py PORT NUM_PROCESSES PROCESS_ID OUT_DIR METHOD[=INIT_FROM] [...]

A fine-tuning method names the run directory it starts from (`finetune_meta=runs/tiny/ulee`): every process
restores that checkpoint onto a device of its own before the run's state is laid out over the processes."""

import os
import signal
import sys

from ulee_core import train  # JAX-free at import: the runtime is joined before any backend starts


def _crash_after(method: str):
    """MULTIPROCESS_SIGKILL_AFTER_CHUNKS=N (set by the test for one process): that process SIGKILLs itself once
    N chunks of its run are on disk, as a crashed host would."""
    n = int(os.environ.get("MULTIPROCESS_SIGKILL_AFTER_CHUNKS", "0"))
    if not n:
        return None
    chunks = []

    def observe(done):
        chunks.append(done)
        if len(chunks) >= n:
            os.kill(os.getpid(), signal.SIGKILL)

    return observe


def main(port: str, num_processes: str, process_id: str, out: str, runs: list[str]) -> None:
    train.start_runtime(None, f"127.0.0.1:{port}", int(num_processes), int(process_id))
    import jax

    from ulee_core import config, driver

    assert jax.process_count() == int(num_processes) and jax.local_device_count() == 1, jax.devices()
    for run in runs:
        method, _, init_from = run.partition("=")
        sets = dict(init_from=init_from) if init_from else {}
        cfg = config.preset(method, "tiny", total_steps=4 * 64 * 2, **sets)  # conftest.TINY_STEPS
        driver.train(cfg, f"{out}/{method}", progress=False, log=print, after_chunk=_crash_after(method))


if __name__ == "__main__":
    main(*sys.argv[1:5], sys.argv[5:])
