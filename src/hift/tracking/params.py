"""Parameters of the HiFT tracker (no torch here, so the command line can list them cheaply)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping

# crop sides the box decoding assumes (hift.models.grid: cells at 16 j + 63 on a 287 crop)
FIXED_EXEMPLAR_SIZE = 127
FIXED_INSTANCE_SIZE = 287


@dataclass
class TrackerParams:
    """Inference parameters; the defaults are the published ones.

    ``cls1_weight`` and ``cls2_weight`` are the published ``w2`` and ``w3`` (weights of the
    two-class softmax score and of the circular-label score).

    ``template_update`` is not in the published tracker (0 = its fixed first-frame template): every
    ``template_update_every`` frames the template features become ``(1 - u) x`` the first frame's
    ``+ u x`` those of a template crop at the current box (a linear template update, anchored to the
    first frame so that the template cannot drift away from the target for good).

    ``online_filter`` is not in the published tracker either (0 = off): 1 locates the target with a
    correlation filter learnt online on the search crop's backbone features
    (:mod:`hift.tracking.online`), and the network's box at the grid cell nearest to the filter's
    peak gives the size. ``online_lr`` is the filter's learning rate, ``online_sigma`` its label's
    standard deviation and ``online_mask`` its training window, both in target sizes;
    ``online_lambda`` its relative regularisation. With the filter, ``update`` returns the filter's
    peak relative to the first frame's as its score (0 when it found nothing: below 0.1, where
    the network's choice is kept and the filter learns nothing from the frame).

    ``scale_filter`` is not in the published tracker either (0 = off): W > 0 multiplies the
    network's smoothed size by ``factor ** W``, where ``factor`` is how much larger a scale filter
    learnt online on the video (DSST's, :mod:`hift.tracking.scale`) finds the target;
    ``scale_filter_lr`` is that filter's learning rate.
    """

    exemplar_size: int = FIXED_EXEMPLAR_SIZE
    instance_size: int = FIXED_INSTANCE_SIZE
    context_amount: float = 0.5
    penalty_k: float = 0.08
    window_influence: float = 0.42
    lr: float = 0.30
    cls1_weight: float = 1.0
    cls2_weight: float = 1.0
    min_size: float = 10.0
    template_update: float = 0.0
    template_update_every: int = 5
    online_filter: int = 0
    online_lr: float = 0.02
    online_sigma: float = 0.25
    online_lambda: float = 0.01
    online_mask: float = 1.5
    scale_filter: float = 0.0
    scale_filter_lr: float = 0.025

    def with_overrides(self, overrides: Mapping[str, Any], where: str = "tracker parameters") -> "TrackerParams":
        """A copy with ``overrides`` applied; unknown names and out-of-range values are one-line
        :class:`~hift.errors.InputError`s naming ``where`` (a file, or ``--param``)."""
        from hift.errors import InputError

        known = {f.name: f.type for f in fields(self)}
        values = {}
        for name, value in overrides.items():
            if name not in known:
                raise InputError(f"{where}: unknown tracker parameter {name!r} (known: {', '.join(known)})")
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise InputError(f"{where}: tracker parameter {name} must be a number, got {value!r}") from None
            if known[name] in (int, "int"):
                if number != int(number):
                    raise InputError(f"{where}: tracker parameter {name} must be an integer, got {value!r}")
                number = int(number)
            values[name] = number
        params = replace(self, **values)
        params.check(where)
        return params

    def check(self, where: str = "tracker parameters") -> None:
        """Ranges that keep the tracker meaningful (weights and rates in [0, 1], sizes positive)."""
        from hift.errors import InputError

        self._check_ranges(where)
        for name, fixed in (("exemplar_size", FIXED_EXEMPLAR_SIZE), ("instance_size", FIXED_INSTANCE_SIZE)):
            if getattr(self, name) != fixed:
                raise InputError(f"{where}: {name} is fixed at {fixed} (the network's 11 x 11 output grid is decoded "
                                 f"for a {FIXED_EXEMPLAR_SIZE} template and a {FIXED_INSTANCE_SIZE} search crop), "
                                 f"got {getattr(self, name)}")
        self._check_positive(where)
        if self.online_filter not in (0, 1):
            raise InputError(f"{where}: online_filter must be 0 (off) or 1 (on), got {self.online_filter}")
        if self.cls1_weight + self.cls2_weight == 0:
            raise InputError(f"{where}: cls1_weight and cls2_weight cannot both be 0")

    def _check_ranges(self, where: str) -> None:
        from hift.errors import InputError

        for name in ("window_influence", "lr", "template_update", "online_lr", "scale_filter", "scale_filter_lr"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"{where}: {name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("penalty_k", "cls1_weight", "cls2_weight"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"{where}: {name} must be finite and >= 0, got {getattr(self, name)}")

    def _check_positive(self, where: str) -> None:
        from hift.errors import InputError

        for name in ("context_amount", "min_size", "template_update_every",
                     "online_sigma", "online_lambda", "online_mask"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"{where}: {name} must be positive, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)
