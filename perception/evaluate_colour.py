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


def jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` (grey or BGR) after JPEG encoding at ``quality`` (OpenCV, 4:2:0 chroma)."""
    import cv2
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def render_scene(scene: str, seed: int, n_lumps: int, touching: float = 0.0,
                 jpeg_quality: int | None = None):
    """(frame, image): the rendered frame and the image a camera would deliver (BGR for colour
    scenes, grey otherwise; JPEG-compressed if ``jpeg_quality``)."""
    from perception.render import colour_scene, conditions, render_belt_frame
    if scene in COLOUR_SCENES:
        look, clook = colour_scene(scene)
        frame = render_belt_frame(seed, n_lumps, appearance=look, colour=clook,
                                  touching_fraction=touching)
        image = frame.colour
    else:
        frame = render_belt_frame(seed, n_lumps, appearance=conditions(scene),
                                  touching_fraction=touching)
        image = frame.image
    return frame, (image if jpeg_quality is None else jpeg(image, jpeg_quality))


def scene_features(scenes, seeds, n_lumps: int = 12, touching: float = 0.1,
                   jpeg_quality: int | None = None, settings=None) -> SceneFeatures:
    """Render one frame per seed and scene, detect lumps on its grey, and label every detection
    that matched a true lump (false detections left out)."""
    from perception.colour import detected_colour_features, to_grey
    from perception.evaluate import match_lumps
    from perception.lumps import detect_lumps
    grey, colour, labels, frames = [], [], [], []
    k = 0
    for scene in scenes:
        for seed in seeds:
            frame, image = render_scene(scene, seed, n_lumps, touching, jpeg_quality)
            matches, _ = match_lumps(frame, detect_lumps(to_grey(image) if image.ndim == 3
                                                         else image, settings))
            matched = [m for m in matches if m.truth is not None]
            grey.extend(m.lump.features for m in matched)
            if image.ndim == 3:
                colour.extend(detected_colour_features(image, [m.lump for m in matched]))
            labels.extend(m.truth.cls for m in matched)
            frames.extend([k] * len(matched))
            k += 1
    return _pack(grey, colour, labels, frames)


def _pack(grey, colour, labels, frames) -> SceneFeatures:
    from perception.colour import COLOUR_FEATURE_NAMES
    from perception.lumps import FEATURE_NAMES
    g = np.array(grey, float).reshape(-1, len(FEATURE_NAMES))
    c = np.array(colour, float).reshape(-1, len(COLOUR_FEATURE_NAMES)) if colour else None
    return SceneFeatures(g, c, list(labels), np.array(frames, int))


def belt_regions(scenes, seeds, per_frame: int = 6, jpeg_quality: int | None = None,
                 settings=None) -> SceneFeatures:
    """Features of belt regions offered as lumps: lump-shaped outlines (40–200 mm at the demo
    camera's 0.27 mm/px) laid at random on frames of the empty belt of each scene (labels
    ``"belt"``)."""
    from perception.background import BeltBackground, reduce
    from perception.colour import colour_features, to_grey
    from perception.lumps import DetectorSettings, region_measure
    from perception.render import _fill_polygon, lump_outline_mm
    s = settings or DetectorSettings()
    grey, colour, frames = [], [], []
    k = 0
    for scene in scenes:
        for seed in seeds:
            _, image = render_scene(scene, seed, 0, 0.0, jpeg_quality)
            g = to_grey(image) if image.ndim == 3 else image
            model = BeltBackground.estimate(reduce(g, s.scale), s.scale, s.contrast)
            rng = np.random.default_rng(20_000 + seed)
            H, W = g.shape
            for _ in range(per_frame):
                poly = lump_outline_mm(rng.uniform(40, 200), rng) / 0.27
                r = float(np.hypot(*poly.T).max()) + 2
                cu, cv = rng.uniform(r, W - r), rng.uniform(r, H - r)
                origin = (int(cu - r), int(cv - r))
                region = np.zeros((int(2 * r) + 1, int(2 * r) + 1), np.uint8)
                _fill_polygon(region, poly + [cu, cv], origin, 255)
                measured = region_measure(g, region, origin, model, s)
                if measured is None:
                    continue
                grey.append(measured[3])
                if image.ndim == 3:
                    colour.append(colour_features(image, region, origin))
                frames.append(k)
            k += 1
    return _pack(grey, colour, ["belt"] * len(grey), frames)
