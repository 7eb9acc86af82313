"""Prior difficulty rankings for the optional `term5` of J (the paper's prior-knowledge tables).

Each ranking ships as `priors/<name>.json` with its source; `performance_rank` gives 1 to the
task with the best published performance. The score `term5` ranks is that rank itself, so the
hardest task gets transfer rank 1 (SPEC section 4: "hardest = 1").
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np

from camrl_jax.config import PRIORS, ConfigError


def load_prior(name: str, task_names) -> np.ndarray:
    """Difficulty scores `[T]` (larger = harder) of `task_names` from prior ranking `name`."""
    if name not in PRIORS or not name:
        raise ConfigError(
            f"unknown prior {name!r}; valid choices: {', '.join(p for p in PRIORS if p)}"
        )
    table = json.loads(resources.files(__package__).joinpath(f"priors/{name}.json").read_text())
    ranks = table["performance_rank"]
    missing = [t for t in task_names if t not in ranks]
    if missing:
        raise ConfigError(
            f"prior {name!r} has no rank for task(s) {', '.join(missing)}; it covers "
            f"{', '.join(ranks)}"
        )
    return np.array([ranks[t] for t in task_names], np.float32)
