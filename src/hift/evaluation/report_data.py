"""The scores a report holds: one tracker's on one dataset (:class:`TrackerScores`) and several
trackers' under one convention (:class:`Report`). Apart from :mod:`hift.evaluation.report`,
which computes and formats them, so that the convention modules that fill them
(:mod:`hift.evaluation.got10k_metrics`, :mod:`hift.evaluation.vot`) need not import it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence as Seq

import numpy as np

from hift.evaluation import conventions as conv


@dataclass
class TrackerScores:
    """One tracker on one dataset (or the mean over datasets)."""

    name: str
    overall: conv.SequenceScores
    fps: Optional[float]
    per_sequence: Dict[str, conv.SequenceScores] = field(default_factory=dict)
    attributes: Dict[str, conv.SequenceScores] = field(default_factory=dict)
    attribute_counts: Dict[str, int] = field(default_factory=dict)
    n_sequences: int = 0
    values: Dict[str, float] = field(default_factory=dict)   # measures beyond OPE's (AO, EAO, ...)

    def value(self, key: str) -> Optional[float]:
        """The measure ``key`` of :data:`conventions.MEASURE_NAMES` (None where unknown)."""
        if key in self.values:
            return self.values[key]
        if key == "fps":
            return self.fps
        return getattr(self, key) if self.overall is not None else None

    @property
    def success_auc(self) -> float:
        return self.overall.success_auc

    @property
    def precision_20(self) -> float:
        return self.overall.precision_20

    @property
    def norm_precision_20(self) -> float:
        return self.overall.norm_precision_20


@dataclass
class Report:
    """Scores of several trackers on one dataset (``dataset`` may be ``mean(A, B)``)."""

    dataset: str
    convention: str
    trackers: Dict[str, TrackerScores]
    n_sequences: int
    attribute_names: Dict[str, str] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)

    @property
    def measures(self) -> Seq[str]:
        """The measures of this report's convention (the table columns), FPS last."""
        return conv.CONVENTION_MEASURES[self.convention]

    def ranked(self, key: Optional[str] = None) -> List[TrackerScores]:
        """Trackers sorted by ``key`` (default: the convention's first measure; best first), ties by name."""
        key = key or self.measures[0]
        sign = 1.0 if key in ("robustness", "failures") else -1.0  # fewer failures rank first

        def order(t: TrackerScores):
            value = t.value(key)
            undefined = value is None or not np.isfinite(value)  # an undefined score (EAO) ranks last
            return (undefined, 0.0 if undefined else sign * float(value), t.name)

        return sorted(self.trackers.values(), key=order)
