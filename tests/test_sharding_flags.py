"""Virtual CPU devices wait for a starved device at a collective instead of ending the process: XLA:CPU's 40 s
rendezvous timeout killed three cpu pre-training runs on 2 devices on a loaded 2-core host (2026-12-22)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CODE = """
import json, os, sys
from ulee_core import sharding
sharding.start_cpu_devices(int(sys.argv[1]))
import jax, jax.numpy as jnp
total = jax.pmap(lambda x: jax.lax.psum(x, "i"), axis_name="i")(jnp.ones(jax.device_count()))
print(json.dumps(dict(flags=os.environ.get("XLA_FLAGS", ""), devices=jax.device_count(), total=float(total[0]))))
"""


def _started(devices: int, flags: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags is not None:
        env["XLA_FLAGS"] = flags
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", CODE, str(devices)], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]  # an unknown XLA flag would abort the process here
    return json.loads(out.stdout.splitlines()[-1])


def test_two_virtual_devices_get_patient_collectives_and_a_users_value_stays():
    got = _started(2, None)
    assert got["devices"] == 2 and got["total"] == 2.0  # the collective ran under the flags
    for k, v in (("terminate", "86400"), ("warn_stuck", "600")):
        assert f"--xla_cpu_collective_call_{k}_timeout_seconds={v}" in got["flags"].split()
    mine = "--xla_cpu_collective_call_terminate_timeout_seconds=7200"
    got = _started(2, mine)
    assert mine in got["flags"].split() and "=86400" not in got["flags"]  # the user's value, once
    assert "--xla_cpu_collective_call_warn_stuck_timeout_seconds=600" in got["flags"].split()
    assert _started(1, None)["flags"] == ""  # one device: no collective, nothing set
