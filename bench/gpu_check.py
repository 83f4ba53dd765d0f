"""The GPU check (run by bench/gpu_check.sh): on the machine's real devices, in one go,

1. the devices JAX sees;
2. a smoke test: every method trains two tiny batches (fine-tuning methods from the tiny ULEE and DIAYN runs),
   and, where there are several devices, a tiny RL2 run and the exploration protocol on 1 device equal the same
   on all of them (1e-5 on the metrics; the same episodes);
3. one paper-preset batch of RL2 and of ULEE (2,048 environments x 5,120-step lifetimes, the paper's PPO
   minibatches; `--quick`: 1,024-step lifetimes), each in a fresh process (bench/train_speed.py): compile seconds,
   policy steps/s, peak device memory;
4. the exploration protocol at 16,384 environments x 20 episodes with a paper-size network (compiled first on
   one episode: the same program), in episodes/s and policy steps/s;

and, last, one summary line. `--tiny` shrinks every size so that the whole check runs on a CPU in minutes
(`JAX_PLATFORMS=cpu bench/gpu_check.sh --tiny`: the dry run of the script itself, not a measurement).
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from common import paper_size_policy, peak_device_gib  # noqa: E402

from ulee_core import config, driver, registry  # noqa: E402
from ulee_core import evaluate as evaluate  # noqa: E402

TINY_STEPS = 4 * 64 * 2  # two batches of the tiny preset


def say(msg: str) -> None:
    print(f"[gpu_check {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def smoke(tmp: Path) -> tuple[int, int, str]:
    """(methods passed, methods tried, equality verdict)."""
    passed = 0
    runs = {}
    order = sorted(registry.METHODS, key=lambda m: registry.method(m).requires_init)  # sources first
    for method in order:
        spec = registry.method(method)
        sets = dict(init_from=str(runs[spec.init_from[0]])) if spec.requires_init else {}
        t0 = time.perf_counter()
        try:
            cfg = config.preset(method, "tiny", total_steps=TINY_STEPS, **sets)
            m = driver.train(cfg, tmp / method, progress=False, log=lambda *_: None, devices=1)
            ok = len(m) == 2 and bool(np.isfinite(driver.learning_metrics(m).to_numpy(float)).all())
        except Exception as e:  # a smoke test reports every method, then fails the summary
            ok = False
            say(f"  {method}: FAILED: {type(e).__name__}: {e}")
        runs[method] = tmp / method
        passed += ok
        say(f"  {method}: {'ok' if ok else 'FAILED'} ({time.perf_counter() - t0:.1f}s)")
    n = jax.device_count()
    if n == 1:
        return passed, len(order), "skipped (1 device)"
    cfg = config.preset("rl2", "tiny", total_steps=TINY_STEPS, num_envs=4 * n)
    one = driver.train(cfg, tmp / "rl2-one", progress=False, log=lambda *_: None, devices=1)
    all_ = driver.train(cfg, tmp / "rl2-all", progress=False, log=lambda *_: None, devices=n)
    diff = float(np.abs(driver.learning_metrics(one).to_numpy() - driver.learning_metrics(all_).to_numpy()).max())
    who = evaluate.from_checkpoint(tmp / "ulee")
    kw = dict(runs=4 * n, episodes=3, progress=False, log=lambda *_: None)
    same = evaluate.evaluate("exploration", who, devices=1, **kw).equals(
        evaluate.evaluate("exploration", who, devices=n, **kw)
    )
    verdict = "ok" if diff < 1e-5 and same else "FAILED"
    say(f"  1 vs {n} devices: rl2 metrics max |diff| {diff:.2e}; exploration episodes identical: {same} -> {verdict}")
    return passed, len(order), verdict


def train_batch(method: str, envs: int, lifetime: int, minibatches: int, preset: str) -> dict:
    """bench/train_speed.py in a fresh process (its own peak memory): the values of its last line."""
    cmd = [sys.executable, str(ROOT / "bench" / "train_speed.py"), "--method", method, "--preset", preset]
    cmd += ["--num-envs", str(envs), "--lifetime", str(lifetime), "--minibatches", str(minibatches)]
    say(f"  {' '.join(cmd[1:])}")
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    lines = [line for line in out.stdout.splitlines() if line.strip()]
    for line in lines[:-1]:
        say(f"    {line}")
    if out.returncode != 0 or not lines:
        say(f"    FAILED (exit {out.returncode}): {out.stderr[-2000:]}")
        return {}
    say(f"    {lines[-1]}")
    return {k: float(v) for k, v in (kv.split("=") for kv in lines[-1].split())}


def exploration(envs: int, episodes: int, benchmark: str, num_rulesets: int) -> dict:
    who = paper_size_policy(benchmark)
    kw = dict(runs=envs, env_chunk=envs, progress=False, num_rulesets=num_rulesets, log=lambda *_: None)
    t0 = time.perf_counter()
    evaluate.evaluate("exploration", who, episodes=1, **kw)  # compiles the step chunk every episode count shares
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    df = evaluate.evaluate("exploration", who, episodes=episodes, **kw)
    dt = time.perf_counter() - t0
    res = dict(compile_s=compile_s, seconds=dt, eps=len(df) / dt, sps=float(df.length.sum()) / dt)
    say(
        f"  exploration {envs:,} envs x {episodes} episodes of {benchmark}: {dt:.1f}s after {compile_s:.1f}s "
        f"(compile + 1 episode); {res['eps']:,.0f} episodes/s, {res['sps']:,.0f} policy steps/s; "
        f"peak device memory {peak_device_gib():.2f} GiB"
    )
    return res


def _int(x) -> str:
    return "nan" if x is None or x != x else f"{x:.0f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1,024-step lifetimes for the paper batches (not 5,120)")
    ap.add_argument("--tiny", action="store_true", help="every size tiny: a dry run of the script (e.g. on CPU)")
    ap.add_argument("--benchmark", default="4rooms-small")
    args = ap.parse_args()
    t_all = time.perf_counter()
    devs = jax.devices()
    say(f"jax {jax.__version__}, backend {jax.default_backend()}, {len(devs)} device(s): {devs}")
    with tempfile.TemporaryDirectory() as tmp:
        say("smoke test: every method, tiny preset, 2 batches")
        passed, tried, equal = smoke(Path(tmp))
    if args.tiny:
        envs, lifetime, mb, preset, x_envs, x_eps, rulesets = 16, 256, 2, "cpu", 32, 3, 10_000
    else:
        envs, lifetime, mb, preset, x_envs, x_eps, rulesets = (
            2048,
            1024 if args.quick else 5120,
            16,
            "paper",
            16_384,
            20,
            1_000_000,
        )
    say(f"one {preset}-preset batch: {envs} envs x {lifetime}-step lifetimes, {mb} PPO minibatches")
    speed = {m: train_batch(m, envs, lifetime, mb, preset) for m in ("rl2", "ulee")}
    say(f"exploration protocol: {x_envs:,} environments x {x_eps} episodes")
    try:
        ex = exploration(x_envs, x_eps, args.benchmark, rulesets)
    except Exception as e:  # e.g. out of device memory: reported, and the summary says so
        say(f"  exploration FAILED: {type(e).__name__}: {str(e)[:500]}")
        ex = {}
    ok = passed == tried and equal != "FAILED" and all(speed.values()) and bool(ex)
    summary = dict(
        device=devs[0].device_kind,
        devices=len(devs),
        smoke=f"{passed}/{tried}",
        equality=equal.split(" ")[0],
        rl2_sps=_int(speed["rl2"].get("policy_sps")),
        rl2_compile_s=speed["rl2"].get("compile_s"),
        ulee_sps=_int(speed["ulee"].get("policy_sps")),
        ulee_compile_s=speed["ulee"].get("compile_s"),
        peak_device_gib=max((s["peak_device_gib"] for s in speed.values() if s), default=float("nan")),
        explore_eps=_int(ex.get("eps")),
        explore_sps=_int(ex.get("sps")),
        total_s=round(time.perf_counter() - t_all),
        sizes="tiny" if args.tiny else ("quick" if args.quick else "paper"),
    )
    print("gpu_check " + ("PASS " if ok else "FAIL ") + " ".join(f"{k}={v}" for k, v in summary.items()), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
