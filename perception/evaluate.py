"""Scoring detections against the renderer's ground truth (used by tests and benchmarks)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.lumps import Lump
from perception.render import BeltFrame, LumpTruth


@dataclass
class Match:
    lump: Lump
    truth: LumpTruth | None      # None: a detection that is no lump (false positive)

    @property
    def centroid_error_px(self) -> float:
        """Distance from the detected centroid to the true outline centroid, px."""
        return float(np.hypot(self.lump.u - self.truth.centroid_px[0],
                              self.lump.v - self.truth.centroid_px[1]))


def match_lumps(frame: BeltFrame, lumps: list[Lump]) -> tuple[list[Match], list[LumpTruth]]:
    """Pair each detection with the lump whose label covers most of its outline's pixels.

    Returns (matches, missed): ``missed`` = visible true lumps no detection was paired with.
    A true lump claimed by two detections keeps the first; the second becomes unmatched.
    """
    import cv2
    claimed: set[int] = set()
    matches = []
    for lump in lumps:
        x, y, w, h = lump.bbox
        mask = np.zeros((h, w), np.uint8)
        cv2.drawContours(mask, [(lump.contour - [x, y]).reshape(-1, 1, 2).astype(np.int32)],
                         0, 1, thickness=-1)
        labels = frame.labels[y:y + h, x:x + w][mask.astype(bool)]
        labels = labels[labels > 0]
        truth = None
        if labels.size:
            idx = int(np.bincount(labels).argmax()) - 1
            if idx not in claimed and np.mean(labels == idx + 1) > 0.5:
                claimed.add(idx)
                truth = frame.lumps[idx]
        matches.append(Match(lump, truth))
    missed = [t for t in frame.lumps if t.visible and t.index not in claimed]
    return matches, missed


def precision_recall(true_labels: list[str], predicted: list[str], positive: str
                     ) -> tuple[float, float]:
    """Precision and recall of ``positive`` (nan where undefined)."""
    t = np.asarray(true_labels) == positive
    p = np.asarray(predicted) == positive
    tp = float(np.sum(t & p))
    precision = tp / p.sum() if p.sum() else float("nan")
    recall = tp / t.sum() if t.sum() else float("nan")
    return precision, recall


def labelled_features(seeds, n_lumps: int = 12, settings=None, **render_kw
                      ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Render one frame per seed, detect lumps and label them from the ground truth.

    Returns features (N, F), true classes (N,) and border flags (N,) of every detection that
    matched a lump (false positives are left out).
    """
    from perception.lumps import detect_lumps
    from perception.render import render_belt_frame
    feats, labels, border = [], [], []
    for seed in seeds:
        frame = render_belt_frame(seed, n_lumps, **render_kw)
        matches, _ = match_lumps(frame, detect_lumps(frame.image, settings))
        for m in matches:
            if m.truth is not None:
                feats.append(m.lump.features)
                labels.append(m.truth.cls)
                border.append(m.lump.border)
    n_features = len(feats[0]) if feats else 0
    return (np.array(feats).reshape(-1, n_features), labels, np.array(border, bool))
