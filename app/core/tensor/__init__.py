"""The plan tensors and their algebra (paper sections 3.4 and 4): encodings, CP-ALS and the rank search for R*,
the residual and the conflict score CS, CC, Tucker (HOSVD), the occupancy encoding and the analysis that puts them
together. Pure numerics (numpy, scipy); tensorly checks our CP and Tucker in the tests. The names below load on
first use.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CPRankResult": "app.core.tensor.rank_search",
    "CPResult": "app.core.tensor.cp",
    "PhaseSegment": "app.core.tensor.tucker",
    "SearchBudget": "app.core.tensor.cp",
    "TuckerResult": "app.core.tensor.tucker",
    "WarmStart": "app.core.tensor.rank_search",
    "cell_indices": "app.core.tensor.occupancy",
    "coordination_complexity": "app.core.tensor.scores",
    "cp_als": "app.core.tensor.cp",
    "cp_rank_search": "app.core.tensor.rank_search",
    "cp_to_tensor": "app.core.tensor.cp",
    "default_tucker_ranks": "app.core.tensor.tucker",
    "hard_tensor": "app.core.tensor.encoding",
    "occupancy_matrix": "app.core.tensor.occupancy",
    "occupancy_vertex_conflicts": "app.core.tensor.occupancy",
    "pair_scores_above": "app.core.tensor.scores",
    "pair_scores_by_step": "app.core.tensor.scores",
    "residual": "app.core.tensor.scores",
    "residual_detections": "app.core.tensor.scores",
    "residual_norms": "app.core.tensor.scores",
    "separable_rank_bound": "app.core.tensor.rank_search",
    "soft_tensor": "app.core.tensor.encoding",
    "tucker_hosvd": "app.core.tensor.tucker",
    "tucker_rank_problem": "app.core.models",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'app.core.tensor' has no attribute '{name}'")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
