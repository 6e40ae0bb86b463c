"""What a convention computes for one sequence (or a mean of sequences): the success,
precision and normalized precision curves, defined apart from the conventions that fill them so
that every convention module (:mod:`hift.evaluation.conventions`,
:mod:`hift.evaluation.pytracking`) can build them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

PRECISION_AT = 20          # index of 20 px in conventions.PRECISION_THRESHOLDS
NORM_PRECISION_AT = 20     # index of 0.20 in conventions.NORM_PRECISION_THRESHOLDS


@dataclass
class SequenceScores:
    """Curves of one sequence (or a mean of sequences) under one convention."""

    success_curve: np.ndarray          # (21,)
    precision_curve: np.ndarray        # (51,)
    norm_precision_curve: np.ndarray   # (51,)
    n_frames: int                      # frames in the denominator
    average_overlap: Optional[float] = None  # mean IoU over scored frames, where the convention defines it

    @property
    def success_auc(self) -> float:
        """Mean of the 21 success values (area under the success curve)."""
        return float(np.mean(self.success_curve))

    @property
    def precision_20(self) -> float:
        """Precision at 20 px."""
        return float(self.precision_curve[PRECISION_AT])

    @property
    def norm_precision_20(self) -> float:
        """Normalized precision at 0.2."""
        return float(self.norm_precision_curve[NORM_PRECISION_AT])
