"""Training a lump classifier from labelled images (``sortcal train-classifier``).

A data set is a directory of images and a directory of masks: each mask is a PNG with the
image's name (``frame_001.png`` for ``frame_001.jpg``) and its size, where a class's lumps are
painted in that class's colour (CLASSES.json: ``{"coal": [128, 0, 0], "gangue": [0, 128, 0]}``,
RGB); every other colour is background. Each connected region (8-neighbour) of a class colour
is one labelled lump; regions smaller than ``min_region_px`` are ignored (stray paint).

Features are those the detector computes (:func:`perception.lumps.region_measure`), from the
labelled region and a belt model estimated from the rest of the image, so a model trained here
sees what ``sortcal detect`` will give it. With colour images (``features="auto"`` when every
image is colour, or ``"colour"``) the colour features of :mod:`perception.colour` follow them
(the grey ones come from the image's luma, as the detector's do); ``"grey"`` uses the luma only.

``augment_jpeg``: every image is also used after JPEG compression at these qualities (same
masks, same image: k-fold holds the copies out with their original), so that the model learns
what compression does to texture (MJPG cameras, compressed recordings).

:func:`cross_validate` reports k-fold figures with whole images held out (lumps of one image
share light and camera settings: holding out lumps one by one would flatter the model).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclass
class Labelled:
    """Labelled lumps: features (N, F), class names (N,), index of their image (N,)."""

    features: np.ndarray
    labels: list[str]
    image_index: np.ndarray
    images: list[str]
    augmented: np.ndarray | None = None     # (N,) bool: from a JPEG-compressed copy

    @property
    def feature_names(self) -> tuple[str, ...]:
        return _feature_names(self.features.shape[1] == len(_feature_names(True)))

    def originals(self) -> "Labelled":
        """The lumps of the images as given (without the augmented copies)."""
        if self.augmented is None or not self.augmented.any():
            return self
        keep = ~self.augmented
        return Labelled(self.features[keep], [v for v, k in zip(self.labels, keep, strict=True)
                                              if k], self.image_index[keep], self.images,
                        self.augmented[keep])


def read_classes(path: str) -> dict[str, tuple[int, int, int]]:
    """CLASSES.json → {name: (r, g, b)}; InputError naming the file and the class."""
    from calib.session import parse_json_bytes, read_bytes
    data = read_bytes(Path(path))
    raw = parse_json_bytes(data, str(path))          # a BOM is fine; errors name the file
    if isinstance(raw, dict):
        names = [k for k, _ in json.loads(data, object_pairs_hook=lambda pairs: pairs)]
        twice = sorted({k for k in names if names.count(k) > 1})
        if twice:
            raise InputError(f"class {twice[0]!r} appears twice (JSON keeps only the last "
                             "colour)", source=path)
    if not isinstance(raw, dict) or len(raw) < 2:
        raise InputError("expected an object mapping at least two class names to RGB colours",
                         source=path)
    out = {}
    for name, rgb in raw.items():
        ok = (isinstance(rgb, list) and len(rgb) == 3
              and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255
                      for c in rgb))
        if not ok:
            raise InputError(f"class {name!r}: colour must be [r, g, b] integers 0–255, got "
                             f"{rgb!r}", source=path)
        if name == "unknown" or not name:
            raise InputError(f"class name {name!r} is reserved or empty", source=path)
        out[name] = tuple(rgb)
    if len(set(out.values())) < len(out):
        raise InputError("two classes share a colour", source=path)
    return out


def pair_files(images_dir: str, masks_dir: str) -> list[tuple[Path, Path]]:
    """(image, mask) pairs: every image in ``images_dir`` with its ``<stem>.png`` mask."""
    idir, mdir = Path(images_dir), Path(masks_dir)
    for d, what in ((idir, "--images"), (mdir, "--masks")):
        if not d.is_dir():
            raise InputError(f"{what}: not a directory", source=str(d))
    images = sorted(p for p in idir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError("no images (png, jpg, tif, bmp)", source=str(idir))
    pairs = []
    for img in images:
        mask = mdir / (img.stem + ".png")
        if not mask.is_file():
            raise InputError(f"no mask for image {img.name} (expected {mask.name})",
                             source=str(mdir))
        pairs.append((img, mask))
    return pairs


def _read(path: Path) -> np.ndarray:
    """BGR uint8 (H, W, 3) (a grey file gives three equal channels); 8-bit files only, as
    ``sortcal detect`` takes (OpenCV would otherwise scale a 16-bit file down silently)."""
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if img is None:
        raise InputError("cannot read as an image", source=str(path))
    if img.dtype != np.uint8:
        raise InputError(f"expected 8-bit pixels, got {img.dtype}", source=str(path))
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(f"expected grey, BGR or BGRA pixels, got shape {img.shape}",
                         source=str(path))
    return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR) if img.shape[2] == 4 else img


FEATURE_SETS = ("auto", "grey", "colour")


def check_colour(image: np.ndarray, path: Path, features: str, first: tuple[Path, bool] | None
                 ) -> bool:
    """Whether ``image`` gives colour features: never for ``"grey"``; for ``"colour"`` it
    must be a colour image; for ``"auto"`` it is whatever it is, but like the ``first``
    image (path, colour) of the data set (a mix of colour and grey images is refused)."""
    from perception.colour import is_colour
    if features not in FEATURE_SETS:
        raise InputError(f"features must be one of {', '.join(FEATURE_SETS)}, got {features!r}")
    if features == "grey":
        return False
    colour = is_colour(image)
    if features == "colour" and not colour:
        raise InputError("--features colour: this image is grey", source=str(path))
    if first is not None and colour != first[1]:
        raise InputError(f"mixed colour and grey images ({first[0].name} is "
                         f"{'colour' if first[1] else 'grey'}, this one not): choose "
                         "--features grey or colour", source=str(path))
    return colour


def image_regions(grey: np.ndarray, mask_bgr: np.ndarray, classes: dict, settings,
                  min_region_px: int, bgr: np.ndarray | None = None
                  ) -> list[tuple[str, np.ndarray]]:
    """(class, features) of every labelled region of one image; with ``bgr`` (the colour
    image) the colour features follow the grey ones."""
    import cv2

    from perception.background import BeltBackground, reduce
    from perception.colour import colour_features
    from perception.lumps import region_measure
    painted = {name: np.all(mask_bgr == (b, g, r), axis=2).astype(np.uint8)
               for name, (r, g, b) in classes.items()}
    anything = np.zeros(grey.shape, np.uint8)
    for m in painted.values():
        anything |= m
    sc = settings.scale
    small = reduce(grey, sc)
    h, w = small.shape
    exclude = cv2.resize(anything.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0
    model = BeltBackground.estimate(small, sc, settings.contrast, exclude=exclude)
    out = []
    for name, m in painted.items():
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        for k in range(1, n):
            x, y, bw, bh, area = stats[k]
            if area < min_region_px:
                continue
            region = (labels[y:y + bh, x:x + bw] == k).astype(np.uint8) * 255
            measured = region_measure(grey, region, (int(x), int(y)), model, settings)
            if measured is None:
                continue
            f = measured[3]
            if bgr is not None:
                f = np.concatenate([f, colour_features(bgr, region, (int(x), int(y)), anything,
                                                       settings.feature_inset_px)])
            out.append((name, f))
    return out


def load_labelled(images_dir: str, masks_dir: str, classes: dict, settings=None,
                  min_region_px: int = 64, progress: bool = False, features: str = "auto",
                  augment_jpeg: tuple[int, ...] = ()) -> Labelled:
    """Features and labels of every labelled region of the data set (module docstring)."""
    from perception.colour import to_grey
    from perception.evaluate_colour import jpeg
    from perception.lumps import DetectorSettings
    settings = settings or DetectorSettings()
    pairs = pair_files(images_dir, masks_dir)
    feats, labels, index, augmented = [], [], [], []
    first: tuple[Path, bool] | None = None
    iterator = enumerate(pairs)
    if progress:
        try:                         # tqdm comes with the 'calib' extra, not 'perception'
            from tqdm import tqdm
            iterator = tqdm(iterator, total=len(pairs), desc="images", unit="image")
        except ModuleNotFoundError:
            log.info("no progress bar: tqdm is not installed")
    for i, (img_path, mask_path) in iterator:
        image, mask = _read(img_path), _read(mask_path)
        colour = check_colour(image, img_path, features, first)
        first = first or (img_path, colour)
        if mask.shape[:2] != image.shape[:2]:
            raise InputError(f"mask is {mask.shape[1]}×{mask.shape[0]} px, its image "
                             f"{img_path.name} {image.shape[1]}×{image.shape[0]} px",
                             source=str(mask_path))
        _warn_foreign_paint(mask, mask_path, classes)
        for q in (None, *augment_jpeg):
            bgr = image if q is None else jpeg(image, q)
            for name, f in image_regions(to_grey(bgr), mask, classes, settings, min_region_px,
                                         bgr if colour else None):
                feats.append(f)
                labels.append(name)
                index.append(i)
                augmented.append(q is not None)
    names = _feature_names(first is not None and first[1])
    return Labelled(np.array(feats, float).reshape(-1, len(names)), labels,
                    np.array(index, int), [str(p[0]) for p in pairs], np.array(augmented, bool))


def _warn_foreign_paint(mask: np.ndarray, path: Path, classes: dict) -> None:
    """Log a warning for a mask painted (not black) but in no class colour at all: usually
    colours given as BGR instead of RGB, or a mask saved as grey."""
    painted = np.any(mask != 0, axis=2)
    if not painted.any():
        return
    known = np.zeros(painted.shape, bool)
    for r, g, b in classes.values():
        known |= np.all(mask == (b, g, r), axis=2)
    if known.any():
        return
    colours, counts = np.unique(mask[painted], axis=0, return_counts=True)
    top = [tuple(int(c) for c in colours[i][::-1]) for i in np.argsort(counts)[::-1][:3]]
    log.warning("%s: painted, but in no class colour of CLASSES.json (most common RGB %s): its "
                "lumps are not used — colours as RGB, not BGR? a mask saved as grey?", path,
                ", ".join(map(str, top)))


def _feature_names(colour: bool) -> tuple[str, ...]:
    from perception.classify import COLOUR_FEATURES, GREY_FEATURES
    return COLOUR_FEATURES if colour else GREY_FEATURES


def confusion_report(true: list[str], predicted: list[str], classes: list[str]) -> dict:
    """Accuracy, per-class precision/recall, confusion matrix (rows true, columns predicted,
    with ``unknown`` as a last column), and the share labelled ``unknown``."""
    from perception.classify import UNKNOWN
    cols = list(classes) + [UNKNOWN]
    t, p = np.asarray(true), np.asarray(predicted)
    matrix = [[int(np.sum((t == a) & (p == b))) for b in cols] for a in classes]
    per_class = {}
    for c in classes:
        tp = float(np.sum((t == c) & (p == c)))
        per_class[c] = {"n": int(np.sum(t == c)),
                        "precision": tp / np.sum(p == c) if np.sum(p == c) else None,
                        "recall": tp / np.sum(t == c) if np.sum(t == c) else None}
    return {"n": int(t.size), "accuracy": float(np.mean(t == p)) if t.size else None,
            "unknown_fraction": float(np.mean(p == UNKNOWN)) if t.size else None,
            "per_class": per_class, "confusion": {"rows": list(classes), "columns": cols,
                                                  "matrix": matrix}}


def cross_validate(data: Labelled, folds: int, seed: int = 0, test: Labelled | None = None,
                   **fit_kw) -> dict:
    """k-fold figures with whole images held out: every lump is predicted by a model that did
    not see its image. Needs at least ``folds`` images. Models are fitted on ``data``'s
    training folds (augmented copies included) and scored on ``test``'s held-out images
    (default: ``data`` as given, without augmented copies; e.g. the same frames after JPEG
    compression, lump for lump or not, with the same image indices)."""
    from perception.classify import GaussianClassifier
    n_images = len(data.images)
    if folds < 2 or folds > n_images:
        raise ValueError(f"--folds {folds}: need 2 ≤ folds ≤ the number of images "
                         f"({n_images})")
    order = np.random.default_rng(seed).permutation(n_images)
    fold_of_image = np.empty(n_images, int)
    fold_of_image[order] = np.arange(n_images) % folds
    test = data.originals() if test is None else test
    train_fold = fold_of_image[data.image_index]
    test_fold = fold_of_image[test.image_index]
    y = np.asarray(data.labels)
    y_test = np.asarray(test.labels)
    predicted = np.empty(len(y_test), dtype=object)
    for k in range(folds):
        held_out = test_fold == k
        if not held_out.any():
            continue
        train = train_fold != k
        model = GaussianClassifier.fit(data.features[train], y[train],
                                       groups=data.image_index[train], **fit_kw)
        predicted[held_out] = model.classify(test.features[held_out])[0]
    classes = sorted(set(data.labels))
    report = confusion_report(list(y_test), list(predicted), classes)
    report["folds"] = folds
    return report
