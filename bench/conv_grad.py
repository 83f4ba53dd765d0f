"""Why networks.Conv exists: the gradient of flax's lax.conv inside a scan against our patch-matmul Conv.

Times jax.grad of one 2x2 convolution summed over 10 minibatches, written as a lax.scan (as PPO's and the
Difficulty Predictor's minibatch loops are) and unrolled, for the predictor's layer (640 x 12x12x64 -> 32) and
the policy encoder's first layer (10,240 x 5x5x32 -> 16). Last line: slowdown of lax.conv's gradient in a scan
over ours, per layer.
"""

import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ulee_core import networks

LAYERS = {"predictor": ((640, 12, 12, 64), 32), "policy": ((10240, 5, 5, 32), 16)}


def best_of(fn, *args, reps=3):
    fn = jax.jit(fn)
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def grad_fns(model):
    loss = lambda p, x: jnp.mean(model.apply(p, x) ** 2)
    g = jax.grad(loss)
    split = lambda x: x.reshape(10, -1, *x.shape[1:])
    add = lambda a, b: jax.tree.map(jnp.add, a, b)

    def scanned(p, x):
        return jax.lax.scan(lambda c, xi: (add(c, g(p, xi)), None), jax.tree.map(jnp.zeros_like, p), split(x))[0]

    def unrolled(p, x):
        out = jax.tree.map(jnp.zeros_like, p)
        for xi in split(x):
            out = add(out, g(p, xi))
        return out

    return scanned, unrolled


def main():
    ratios = {}
    for name, (shape, feat) in LAYERS.items():
        x = jnp.asarray(np.random.default_rng(0).random(shape), jnp.float32)
        row = {}
        for impl, model in (
            ("lax.conv", nn.Conv(feat, (2, 2), padding="VALID")),
            ("patch matmul", networks.Conv(feat, (2, 2), padding="VALID")),
        ):
            p = model.init(jax.random.key(0), x[:1])
            scanned, unrolled = grad_fns(model)
            row[impl] = best_of(scanned, p, x)
            print(
                f"{name:9s} {impl:12s} grad in scan {row[impl]:.3f}s  unrolled {best_of(unrolled, p, x):.3f}s",
                flush=True,
            )
        ratios[name] = row["lax.conv"] / row["patch matmul"]
    print(f"{jax.devices()[0].device_kind}: " + " ".join(f"{k}_slowdown={v:.1f}" for k, v in ratios.items()))


if __name__ == "__main__":
    main()
