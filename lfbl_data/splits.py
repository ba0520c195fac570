"""Which episodes a learner holds out: one seeded rule that the importer and the learners share, so a
pedal map fitted at import time never sees the episodes the learners are scored on."""

from __future__ import annotations

import numpy as np

from lfbl_data.errors import LfblError

HOLDOUT = 0.2
"""The learners' default held-out fraction of episodes."""


def heldout_episodes(episodes: np.ndarray, fraction: float = HOLDOUT, seed: int = 0) -> np.ndarray:
    """A seeded random ``fraction`` of the distinct, sorted ``episodes``, at least one of them and at
    least one left over.

    Raises:
        LfblError: fewer than two episodes.
    """
    if len(episodes) < 2:
        raise LfblError(
            f"the log holds {len(episodes)} episode(s); learning needs at least 2 (one is held out for "
            "evaluation): collect more episodes"
        )
    rng = np.random.default_rng(seed)
    count = min(len(episodes) - 1, max(1, round(fraction * len(episodes))))
    return rng.choice(episodes, size=count, replace=False)
