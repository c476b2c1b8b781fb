"""Built-in procedural scenarios (maps + rule-based traffic): `rectify prepare synthetic --num N`.

Splits: train 80 %, val 10 %, test 10 % of ``--num`` (evaluation split: test). Each split is a
range of generator indices; the ranges start on scene-group boundaries, so no two splits share a
simulated scene.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

from rectify.scenarios.sources.synthetic.generator import GROUP_SIZE, SyntheticConfig, generate
from rectify.scenarios.storage import PreparedSplits

MAX_NUM = 100_000_000  # scenario indices are seeds of int64 generators; 1e8 scenarios are ~TBs already


@dataclass(frozen=True)
class SyntheticPrepareConfig:
    """``rectify prepare synthetic``: how many scenarios, how many processes, the generator's knobs."""

    num: int = field(default=1000, metadata={"help": "total number of scenarios"})
    workers: int = field(default=2, metadata={"help": "generator processes"})
    generator: SyntheticConfig = SyntheticConfig()

    def __post_init__(self) -> None:
        if not isinstance(self.num, int) or self.num < 3:
            raise ValueError(f"--num must be at least 3 (one scenario per split), got {self.num}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")


def split_ranges(num: int) -> dict[str, range]:
    """Generator index ranges of the train / val / test splits for ``num`` scenarios in total."""
    if num < 3:
        raise ValueError(f"--num must be at least 3 (one scenario per split), got {num}")
    if num > MAX_NUM:
        raise ValueError(f"--num {num} is more than this generator writes ({MAX_NUM:,} scenarios at most)")
    n_val = max(1, round(0.1 * num))
    n_test = max(1, round(0.1 * num))
    n_train = num - n_val - n_test
    out, start = {}, 0
    for name, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        out[name] = range(start, start + n)
        start = math.ceil((start + n) / GROUP_SIZE) * GROUP_SIZE
    return out


def prepare(config: SyntheticPrepareConfig, *, progress: bool = False) -> PreparedSplits:
    """The synthetic dataset for ``config`` as ``PreparedSplits`` (lazy generators)."""
    cfg = config.generator
    ranges = split_ranges(config.num)
    splits = {name: generate(cfg, len(r), start=r.start, workers=config.workers, progress=progress)
              for name, r in ranges.items()}
    meta = json.loads(json.dumps({
        "generator": dataclasses.asdict(cfg),
        "num": config.num,
        "index_ranges": {k: [r.start, r.stop] for k, r in ranges.items()},
    }))
    return PreparedSplits("synthetic", splits, "test", meta)
