"""Subprocess of test_multidevice.py: every evaluation protocol of tiny runs on 1 and on 2 virtual CPU devices.

    python tests/multidevice_eval.py OUT_DIR RUN_DIR:PROTOCOL[,PROTOCOL...] [...]

Writes OUT_DIR/<run>-<protocol>-<devices>.parquet (the results frames) and OUT_DIR/refused.txt (the error of
an environment count that does not split over 2 devices)."""

import sys
from pathlib import Path

import jax

jax.config.update("jax_num_cpu_devices", 2)

import numpy as np  # noqa: E402

from ulee_core import evaluate, registry, sharding  # noqa: E402  (after the device count)
from ulee_core import runs as run_dirs  # noqa: E402
from ulee_core.methods import extrinsic_ppo  # noqa: E402

SIZES = dict(runs=4, episodes=3, progress=False, log=lambda *_: None)


def main(out: str, jobs: list[str]) -> None:
    assert jax.device_count() == 2, jax.devices()
    out = Path(out)
    for job in jobs:
        run, _, protocols = job.partition(":")
        who = evaluate.from_checkpoint(run)
        for protocol in protocols.split(","):
            extra = dict(minigrid_envs=["Empty-8x8"]) if protocol == "minigrid" else {}
            if who.skills and protocol == "adaptation":  # DIAYN's both phases: every skill twice, then the best
                extra["episodes"] = 2 * who.skills.num_skills + 2
            for devices in (1, 2):
                df = evaluate.evaluate(protocol, who, devices=devices, **dict(SIZES, **extra))
                df.to_parquet(out / f"{Path(run).name}-{protocol}-{devices}.parquet")
    # DIAYN's best-skill choice before fine-tuning, its selection episodes on 1 and on 2 devices
    tuned = next(Path(j.partition(":")[0]) for j in jobs if Path(j.partition(":")[0]).name == "finetune_diayn")
    cfg = run_dirs.load_config(tuned)
    train_b, eval_b = run_dirs.load_splits(cfg)
    start = registry.implementation(cfg.method).init_state(
        cfg, train_b, eval_b, jax.random.key(cfg.seed), pretrained=run_dirs.pretrained_variables(cfg)
    )
    k_aux = jax.random.split(jax.random.key(cfg.seed), 4)[1]
    for devices in (1, 2):
        mesh = sharding.env_mesh(devices) if devices > 1 else None
        skills = extrinsic_ppo.select_skills(cfg, start.policy, start.carry, k_aux, mesh)
        np.save(out / f"skills-{devices}.npy", np.asarray(skills))
    try:
        first = evaluate.from_checkpoint(jobs[0].partition(":")[0])
        evaluate.evaluate("exploration", first, devices=2, **dict(SIZES, runs=3))
    except ValueError as e:
        (out / "refused.txt").write_text(str(e))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
