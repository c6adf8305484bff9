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


def labelled_features(seeds, n_lumps: int = 12, settings=None, conditions=("default",),
                      touching: float = 0.0, **render_kw
                      ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """Render one frame per seed and named condition, detect lumps (belt estimated per frame)
    and label them from the ground truth.

    Returns features (N, F), true classes (N,), border flags (N,) and the frame each came from
    (N,) of every detection that matched a lump (false positives are left out).
    """
    from perception.lumps import FEATURE_NAMES, detect_lumps
    from perception.render import conditions as named, render_belt_frame
    feats, labels, border, frame_index = [], [], [], []
    k = 0
    for name in conditions:
        look = named(name)
        for seed in seeds:
            frame = render_belt_frame(seed, n_lumps, appearance=look, touching_fraction=touching,
                                      **render_kw)
            matches, _ = match_lumps(frame, detect_lumps(frame.image, settings))
            for m in matches:
                if m.truth is not None:
                    feats.append(m.lump.features)
                    labels.append(m.truth.cls)
                    border.append(m.lump.border)
                    frame_index.append(k)
            k += 1
    return (np.array(feats, float).reshape(-1, len(FEATURE_NAMES)), labels,
            np.array(border, bool), np.array(frame_index, int))


def background_features(seeds, conditions=("default",), per_frame: int = 6, settings=None
                        ) -> np.ndarray:
    """Features (N, F) of belt regions: lump-shaped masks (40–200 mm outlines at the demo
    camera's scale) laid on frames of the empty belt — what a detector that mistook belt,
    light or glints for a lump would hand the classifier."""
    from perception.background import BeltBackground, reduce
    from perception.lumps import FEATURE_NAMES, DetectorSettings, region_measure
    from perception.render import (_fill_polygon, conditions as named, lump_outline_mm,
                                   render_empty_belt)
    s = settings or DetectorSettings()
    out = []
    for name in conditions:
        look = named(name)
        for seed in seeds:
            rng = np.random.default_rng(10_000 + seed)
            image = render_empty_belt(seed, appearance=look)
            model = BeltBackground.estimate(reduce(image, s.scale), s.scale, s.contrast)
            H, W = image.shape
            for _ in range(per_frame):
                poly = lump_outline_mm(rng.uniform(40, 200), rng) / 0.27      # mm → px
                r = float(np.hypot(*poly.T).max()) + 2
                cu, cv = rng.uniform(r, W - r), rng.uniform(r, H - r)
                x0, y0 = int(cu - r), int(cv - r)
                region = np.zeros((int(2 * r) + 1, int(2 * r) + 1), np.uint8)
                _fill_polygon(region, poly + [cu, cv], (x0, y0), 255)
                measured = region_measure(image, region, (x0, y0), model, s)
                if measured is not None:
                    out.append(measured[3])
    return np.array(out, float).reshape(-1, len(FEATURE_NAMES))
