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


SOURCES = ("mu_eval", "fixed", "minigrid")

# salts: the rows' positions when the committed results were evaluated (the key was salted by position then)
PROTOCOLS: dict[str, ProtocolSpec] = {
    "exploration": ProtocolSpec(20, 16_384, 20, "mu_eval", salt=0),
    "adaptation": ProtocolSpec(30, 16_384, 10, "mu_eval", salt=1),
    "pretrain": ProtocolSpec(25, 1_024, 5, "mu_eval", salt=2, curve=True),
    "finetune": ProtocolSpec(30, 2_048, 10, "fixed", salt=3, initialised=True),
    "meta_finetune": ProtocolSpec(25, 1_024, 5, "mu_eval", salt=4, curve=True, initialised=True),
    "minigrid": ProtocolSpec(30, 2_048, 10, "minigrid", salt=5),
}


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
