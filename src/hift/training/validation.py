"""Validation of a training run: one-pass evaluation (OPE) of the tracker on a small sequence set
(by default a fixed synthetic set), scored by success AUC in the ``hift`` convention of
``hift eval``. :class:`SequenceValidator` is what :class:`hift.training.loop.Trainer` calls at
the end of an epoch (``validator(model, device)`` -> mean success AUC).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch


def success_auc(predicted: np.ndarray, ground_truth: np.ndarray) -> float:
    """Success AUC of one sequence as ``hift eval`` scores it by default (the ``hift`` convention:
    every frame is in the denominator, a frame without a valid ground-truth box fails every
    threshold, the first frame counts), computed by :mod:`hift.evaluation.conventions` itself.

    That module is pure numpy and imports nothing above ``hift.errors``: it is imported here, in
    the one place training needs a benchmark score, so that ``best.pt`` is chosen by the number
    ``hift eval`` would report rather than by a look-alike.
    """
    from hift.evaluation.conventions import score_sequence

    return score_sequence(predicted, ground_truth, convention="hift").success_auc


class SequenceValidator:
    """OPE of the HiFT tracker on a fixed sequence set; ``validator(model, device)`` -> mean success AUC.

    The set (:class:`hift.training.config.ValidationConfig`) is a fixed synthetic one by default,
    otherwise a sequence folder. Frames of synthetic sequences are rendered once and kept in memory.
    """

    def __init__(self, config, base_dir: Optional[Path] = None):
        self.config = config
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        self._sequences: Optional[List[Tuple[str, object, np.ndarray]]] = None

    def sequences(self):
        """List of (name, frames, ground truth (N, 4)); frames are arrays or a (source, keys) pair."""
        if self._sequences is not None:
            return self._sequences
        cfg = self.config
        out = []
        if not cfg.root:
            from hift.data.synthetic import make_sequence

            for k in range(max(1, cfg.sequences)):
                frames, boxes = make_sequence(cfg.seed + k, max(2, cfg.frames), (cfg.frame_height, cfg.frame_width))
                out.append((f"synthetic_{k:03d}", list(frames), np.asarray(boxes, dtype=np.float64)))
        else:
            from hift.data.sources import SequenceFolderSource

            root = Path(cfg.root).expanduser()
            root = root if root.is_absolute() else self.base_dir / root
            source = SequenceFolderSource(root, name="validation")
            count = len(source) if cfg.sequences <= 0 else min(cfg.sequences, len(source))
            for index in range(count):
                track = source.track(index)
                n = len(track) if cfg.frames <= 0 else min(cfg.frames, len(track))
                out.append((track.name, (source, list(track.frames[:n])), np.asarray(track.boxes[:n], dtype=np.float64)))
        self._sequences = out
        return out

    @staticmethod
    def _frames(frames):
        if isinstance(frames, tuple):
            source, keys = frames
            for index, key in enumerate(keys):
                image = source.read(key)
                if image is None:
                    from hift.errors import FrameError

                    yield index, FrameError(f"{key}: unreadable frame", index)
                else:
                    yield index, image
        else:
            yield from enumerate(frames)

    def __call__(self, model: torch.nn.Module, device: torch.device) -> float:
        from hift.factory import build_tracker
        from hift.tracking.run import run_tracker

        scores = []
        for name, frames, gt in self.sequences():
            valid = np.flatnonzero(np.isfinite(gt).all(axis=1) & (gt[:, 2] > 0) & (gt[:, 3] > 0))
            if valid.size == 0 or valid[0] != 0:
                continue  # OPE starts from a visible first frame
            tracker = build_tracker(model, backend="eager", device=str(device))
            run = run_tracker(tracker, self._frames(frames), gt[0], skip_bad_frames=True)
            predicted = np.asarray(run.boxes, dtype=np.float64)
            if len(predicted) < len(gt):  # a run stopped early: missing frames count as failures
                predicted = np.vstack([predicted, np.zeros((len(gt) - len(predicted), 4))])
            scores.append(success_auc(predicted, gt))
        return float(np.nanmean(scores)) if scores else float("nan")
