"""Labelled classifier features from rendered frames in grey, in colour and through JPEG
(used by the colour/JPEG classifier benchmark and its tests).

A *scene* names how frames are rendered: a grey condition of
:func:`perception.render.conditions` (``"default"``, ``"uneven"``, ``"dark"``) or a colour
scene of :func:`perception.render.colour_scene` (``"colour"``, ``"overlap"``). Frames may go
through JPEG at ``jpeg_quality`` (as from an MJPG camera or a compressed recording) before
anything sees them. The detector always runs on the grey frame (the luma of a colour one).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.render import COLOUR_SCENES


@dataclass
class SceneFeatures:
    """Per region: grey features (N, 6), colour features (N, 4; None for grey scenes), true
    class (N,), and the frame each came from (N,)."""

    grey: np.ndarray
    colour: np.ndarray | None
    labels: list[str]
    frame: np.ndarray

    def features(self, colour: bool) -> np.ndarray:
        return np.hstack([self.grey, self.colour]) if colour else self.grey


def to_labelled(sets: list[SceneFeatures], colour: bool):
    """One :class:`perception.training.Labelled` of the same frames seen several ways: the
    first set as delivered, the others (e.g. JPEG copies) marked ``augmented``."""
    from perception.training import Labelled
    n_frames = 1 + max(int(s.frame.max()) if len(s.frame) else 0 for s in sets)
    return Labelled(np.vstack([s.features(colour) for s in sets]),
                    [v for s in sets for v in s.labels],
                    np.concatenate([s.frame for s in sets]),
                    [str(i) for i in range(n_frames)],
                    np.concatenate([np.full(len(s.labels), i > 0) for i, s in enumerate(sets)]))


def jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` (grey or BGR) after JPEG encoding at ``quality`` (OpenCV, 4:2:0 chroma)."""
    import cv2
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def render_scene(scene: str, seed: int, n_lumps: int, touching: float = 0.0):
    """(frame, image): the rendered frame and the image a camera would deliver (BGR for colour
    scenes, grey otherwise)."""
    from perception.render import colour_scene, conditions, render_belt_frame
    if scene in COLOUR_SCENES:
        look, clook = colour_scene(scene)
        frame = render_belt_frame(seed, n_lumps, appearance=look, colour=clook,
                                  touching_fraction=touching)
        return frame, frame.colour
    frame = render_belt_frame(seed, n_lumps, appearance=conditions(scene),
                              touching_fraction=touching)
    return frame, frame.image


def delivered(image: np.ndarray, qualities) -> dict:
    """{quality: image as delivered}: None = as rendered, else after JPEG at that quality."""
    return {q: image if q is None else jpeg(image, q) for q in qualities}


def scene_features(scenes, seeds, n_lumps: int = 12, touching: float = 0.1,
                   qualities=(None,), settings=None) -> dict:
    """Render one frame per seed and scene; for each of ``qualities`` (None = uncompressed,
    else a JPEG quality) detect lumps on its grey and label every detection that matched a
    true lump (false detections left out). Returns {quality: SceneFeatures}."""
    from perception.colour import detected_colour_features, to_grey
    from perception.evaluate import match_lumps
    from perception.lumps import detect_lumps
    rows = {q: ([], [], [], []) for q in qualities}
    k = 0
    for scene in scenes:
        for seed in seeds:
            frame, rendered = render_scene(scene, seed, n_lumps, touching)
            for q, image in delivered(rendered, qualities).items():
                grey, colour, labels, frames = rows[q]
                lumps = detect_lumps(to_grey(image) if image.ndim == 3 else image, settings)
                matched = [m for m in match_lumps(frame, lumps)[0] if m.truth is not None]
                grey.extend(m.lump.features for m in matched)
                if image.ndim == 3:
                    colour.extend(detected_colour_features(image, [m.lump for m in matched]))
                labels.extend(m.truth.cls for m in matched)
                frames.extend([k] * len(matched))
            k += 1
    return {q: _pack(*r) for q, r in rows.items()}


def _pack(grey, colour, labels, frames) -> SceneFeatures:
    from perception.colour import COLOUR_FEATURE_NAMES
    from perception.lumps import FEATURE_NAMES
    g = np.array(grey, float).reshape(-1, len(FEATURE_NAMES))
    c = np.array(colour, float).reshape(-1, len(COLOUR_FEATURE_NAMES)) if colour else None
    return SceneFeatures(g, c, list(labels), np.array(frames, int))


def belt_regions(scenes, seeds, per_frame: int = 6, qualities=(None,), settings=None
                 ) -> dict:
    """Features of belt regions offered as lumps: lump-shaped outlines (40–200 mm at the demo
    camera's 0.27 mm/px) laid at random on frames of the empty belt of each scene (labels
    ``"belt"``), for each of ``qualities``. Returns {quality: SceneFeatures}."""
    from perception.lumps import DetectorSettings
    from perception.render import _fill_polygon, lump_outline_mm
    s = settings or DetectorSettings()
    rows = {q: ([], [], [], []) for q in qualities}
    k = 0
    for scene in scenes:
        for seed in seeds:
            _, rendered = render_scene(scene, seed, 0)
            images = delivered(rendered, qualities)
            H, W = rendered.shape[:2]
            rng = np.random.default_rng(20_000 + seed)
            regions = []
            for _ in range(per_frame):
                poly = lump_outline_mm(rng.uniform(40, 200), rng) / 0.27
                r = float(np.hypot(*poly.T).max()) + 2
                cu, cv = rng.uniform(r, W - r), rng.uniform(r, H - r)
                origin = (int(cu - r), int(cv - r))
                region = np.zeros((int(2 * r) + 1, int(2 * r) + 1), np.uint8)
                _fill_polygon(region, poly + [cu, cv], origin, 255)
                regions.append((region, origin))
            for q, image in images.items():
                _offer(image, regions, s, rows[q], k)
            k += 1
    return {q: _pack(*r) for q, r in rows.items()}


def _offer(image: np.ndarray, regions, s, rows, k: int) -> None:
    """Append the features of ``regions`` [(mask, origin)] of ``image`` to ``rows``."""
    from perception.background import BeltBackground, reduce
    from perception.colour import colour_features, to_grey
    from perception.lumps import region_measure
    grey, colour, labels, frames = rows
    g = to_grey(image) if image.ndim == 3 else image
    model = BeltBackground.estimate(reduce(g, s.scale), s.scale, s.contrast)
    for region, origin in regions:
        measured = region_measure(g, region, origin, model, s)
        if measured is None:
            continue
        grey.append(measured[3])
        if image.ndim == 3:
            colour.append(colour_features(image, region, origin, None, s.feature_inset_px))
        labels.append("belt")
        frames.append(k)
