"""Generation time of 1M rulesets for each paper benchmark (the bar is 60 s on 2 cores).
Last line: seconds_per_1m=<the slower of the two>."""

import time

from ulee_core import rulesets


def main():
    worst = 0.0
    for name in ("trivial-1m", "small-1m"):
        t0 = time.perf_counter()
        arrays = rulesets.generate(name, num=1_000_000, seed=42)
        dt = time.perf_counter() - t0
        worst = max(worst, dt)
        info = rulesets.summary(arrays)
        print(
            f"{name}: {dt:.1f}s  distinct goal+rules={info['distinct_goal_rules']:,}  "
            f"num_rules share={ {k: round(v, 3) for k, v in info['num_rules_share'].items()} }  "
            f"hash={rulesets.array_hash(arrays)[:16]}"
        )
    print(f"seconds_per_1m={worst:.1f}")


if __name__ == "__main__":
    main()
