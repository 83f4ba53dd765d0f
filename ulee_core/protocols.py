"""The evaluation protocols of the paper as plain facts (no JAX): sizes, summaries, where environments come
from. Read by the evaluation runner, the results schema and the figures.

| protocol      | paper         | environments                         | episodes | summary              |
|---------------|---------------|--------------------------------------|----------|----------------------|
| exploration   | Fig. 2        | 16,384 fresh mu_eval                 | 20       | reached by episode j |
| adaptation    | Fig. 3a/b     | 16,384 fresh mu_eval                 | 30       | mean of last 10      |
| pretrain      | Fig. 3c       | 1,024 fresh mu_eval per point        | 25       | mean of last 5       |
| finetune      | Fig. 4        | the seed's fixed set of 2,048 tasks  | 30       | mean of last 10      |
| meta_finetune | Fig. 5        | 1,024 fresh mu_eval per point        | 25       | mean of last 5       |
| minigrid      | Table         | 2,048 runs of each MiniGrid env      | 30       | mean of last 10      |
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ProtocolSpec:
    """Sizes of a protocol in the paper preset."""

    episodes: int
    """Sequential episodes per lifetime."""
    runs: int
    """Environments (lifetimes)."""
    last_k: int
    """Episodes averaged for the protocol's summary number."""
    source: str
    """"mu_eval" (fresh environments), "fixed" (the seed's fine-tuning task set) or "minigrid"."""
    salt: int
    """Folded into the evaluation key (evaluate.eval_key): fixed per protocol, so that adding or reordering rows
    never changes another protocol's environments (the committed results are paired on them). Unique."""
    curve: bool = False
    """Evaluated at many checkpoints of a run, each on a fresh set of environments (paper: "at each evaluation
    point, we sample a fresh set")."""
    initialised: bool = False
    """Its runs may start from a pre-trained checkpoint (fine-tuning): results name them by that checkpoint's
    method and carry its training steps (init_steps)."""
    sizes: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)
    """preset -> (runs, episodes) in that preset's plan, for the presets smaller than the paper's (the paper
    preset, and any preset not named, uses `runs` and `episodes`)."""

    def size(self, preset: str) -> tuple[int, int]:
        """(runs, episodes) of the protocol in `preset`'s plan."""
        return tuple(self.sizes.get(preset, (self.runs, self.episodes)))

    @property
    def along_training(self) -> bool:
        """Evaluated at every kept checkpoint of a run (its figure's x axis is training steps): the curve
        protocols and fine-tuning on the fixed task set."""
        return self.curve or self.source == "fixed"

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"ProtocolSpec.source={self.source!r}; allowed values: {list(SOURCES)}")
        for name in ("episodes", "runs", "last_k"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ProtocolSpec.{name} must be >= 1, got {getattr(self, name)!r}")
        for preset, size in self.sizes.items():
            if len(size) != 2 or min(int(v) for v in size) < 1:
                raise ValueError(f"ProtocolSpec.sizes[{preset!r}]={size!r}; allowed values: (runs >= 1, episodes >= 1)")


SOURCES = ("mu_eval", "fixed", "minigrid")

# salts: the rows' positions when the committed results were evaluated (the key was salted by position then)
# sizes: tiny is the notebook tests' and the pipeline smoke run's; cpu the CPU-scale evidence's (docs/cpu-scale.md)
PROTOCOLS: dict[str, ProtocolSpec] = {
    "exploration": ProtocolSpec(20, 16_384, 20, "mu_eval", salt=0, sizes={"tiny": (8, 20), "cpu": (1024, 20)}),
    "adaptation": ProtocolSpec(30, 16_384, 10, "mu_eval", salt=1, sizes={"tiny": (8, 30), "cpu": (1024, 30)}),
    # tiny: the size of tests/test_baselines.py's curve, one compiled program for both
    "pretrain": ProtocolSpec(25, 1_024, 5, "mu_eval", salt=2, curve=True, sizes={"tiny": (4, 25), "cpu": (256, 25)}),
    "finetune": ProtocolSpec(
        30, 2_048, 10, "fixed", salt=3, initialised=True, sizes={"tiny": (4, 30), "cpu": (64, 30)}
    ),
    "meta_finetune": ProtocolSpec(
        25, 1_024, 5, "mu_eval", salt=4, curve=True, initialised=True, sizes={"tiny": (8, 25), "cpu": (64, 25)}
    ),
    "minigrid": ProtocolSpec(30, 2_048, 10, "minigrid", salt=5, sizes={"tiny": (4, 3), "cpu": (16, 30)}),
}


def final_protocols(with_minigrid: bool) -> list[str]:
    """The protocols run on a trained run's final checkpoint (and on the random policy), in table order: every
    protocol not evaluated along training; MiniGrid's only where asked (the table's benchmark)."""
    return [
        name
        for name, spec in PROTOCOLS.items()
        if not spec.along_training and (with_minigrid or spec.source != "minigrid")
    ]


def check_salts(table: dict[str, ProtocolSpec]) -> None:
    """Two protocols with one salt would evaluate on the same environments."""
    seen: dict[int, str] = {}
    for name, spec in table.items():
        if spec.salt in seen:
            raise ValueError(f"protocol {name!r}: salt {spec.salt} is {seen[spec.salt]!r}'s; give it another")
        seen[spec.salt] = name


check_salts(PROTOCOLS)


def protocol_spec(name: str) -> ProtocolSpec:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; allowed values: {list(PROTOCOLS)}")
    return PROTOCOLS[name]
