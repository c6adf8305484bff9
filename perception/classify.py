"""Classification of detected lumps from grey-level and texture features (and colour features
where the camera sees colour), with an out-of-distribution test.

A classifier is any object with ``classify(features) -> (labels, scores)``: ``features`` is
(N, F) float with columns :data:`perception.lumps.FEATURE_NAMES`, ``labels`` a list of N class
names, ``scores`` (N,) floats. Plug in another one by passing it to
:func:`perception.lumps.detect_lumps`, or on the command line with ``--classifier
module:attribute`` (an object, or a callable returning one) or ``--classifier model.json``
(a saved :class:`GaussianClassifier`, e.g. from ``sortcal train-classifier``).

:class:`GaussianClassifier` is quadratic discriminant analysis (one multivariate normal per
class) plus a test of whether a region looks like anything it was trained on: the squared
Mahalanobis distance of its features to each class's normal. A region further from every
class than ``ood_quantile`` (99.5 %) of that class's own training lumps (their distances scaled
by the median ratio of held-out to in-sample distances, :func:`held_out_d2`,
:func:`leave_one_out_d2`) gets the label
``unknown`` (its score is then the share of the nearest class's training lumps that lie even
further: ≈ 0), instead of a confident label; otherwise the label is the most probable class and
the score its posterior probability.

A model records the features it uses (``feature_names``): the detector's grey-level and
texture features :data:`perception.lumps.FEATURE_NAMES`, optionally followed by the colour
features :data:`perception.colour.COLOUR_FEATURE_NAMES` (computed from the colour image around
each detected lump, :func:`classify_lumps`). A colour model cannot classify a grey image
(:class:`FeatureMismatch`); a grey model given a colour image uses its grey (the features it
was trained on) and says so in the log.

The default model, :func:`default_classifier`, is a grey model trained on rendered frames of
every named condition of :func:`perception.render.conditions`, as rendered and after JPEG at
quality 50 and 90 (MJPG cameras), by ``python -m studies.bench.perception
train-classifier`` and stored in ``perception/models/lump_classifier.json``. It knows only what
the renderer draws: train one on labelled images from the real belt (``sortcal
train-classifier``) before trusting it there.
"""
from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from perception.colour import COLOUR_FEATURE_NAMES
from perception.lumps import FEATURE_NAMES

log = logging.getLogger(__name__)

GREY_FEATURES = FEATURE_NAMES
COLOUR_FEATURES = FEATURE_NAMES + COLOUR_FEATURE_NAMES

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "lump_classifier.json"
MODEL_FORMAT = "sortcal-lump-classifier/2"
UNKNOWN = "unknown"


class LumpClassifier(Protocol):
    def classify(self, features: np.ndarray) -> tuple[list[str], np.ndarray]:
        ...


@dataclass
class GaussianClassifier:
    """Quadratic discriminant analysis with an out-of-distribution test (module docstring).

    ``means`` (C, F), ``covariances`` (C, F, F), ``priors`` (C,); ``d2_quantiles`` (C, 101):
    percentiles 0…100 of each class's training lumps' squared Mahalanobis distance to their own
    class; ``ood_threshold`` (C,) the ``ood_quantile`` one. Features are used as they come (QDA
    does not depend on their scale). ``training``: what the model was trained on (free form).
    """

    classes: tuple[str, ...]
    means: np.ndarray
    covariances: np.ndarray
    priors: np.ndarray
    d2_quantiles: np.ndarray
    ood_threshold: np.ndarray
    ood_quantile: float = 0.995
    feature_names: tuple[str, ...] = FEATURE_NAMES
    training: dict = field(default_factory=dict)

    @classmethod
    def fit(cls, features: np.ndarray, labels: Sequence[str], *, equal_priors: bool = True,
            ridge: float = 1e-6, ood_quantile: float = 0.995,
            feature_names: tuple[str, ...] | None = None, groups=None
            ) -> "GaussianClassifier":
        """Fit on (N, F) features and N labels. ``ridge`` × each feature's variance is added to
        each covariance diagonal to keep it invertible. ``feature_names``: the grey features
        (6 columns) or the grey and colour features (10), by default told by F.

        ``groups`` (N,): which image each lump comes from (lumps of one image, and JPEG copies
        of one lump, are alike). The out-of-distribution quantiles are those of the training
        lumps' distances times the median ratio of held-out to in-sample distances (lumps lie
        further from a normal fitted without them): held out by image with ``groups`` (5
        folds, :func:`held_out_d2`), else leave-one-out."""
        X = np.asarray(features, float)
        y = np.asarray(labels)
        classes = tuple(sorted(set(y.tolist())))
        if len(classes) < 2:
            raise ValueError("need examples of at least two classes")
        if UNKNOWN in classes:
            raise ValueError(f"{UNKNOWN!r} is reserved for regions unlike every class")
        ridge_diag = np.diag(ridge * np.maximum(np.var(X, axis=0), 1e-12))
        means, covs, counts = [], [], []
        for c in classes:
            Xc = X[y == c]
            if len(Xc) <= X.shape[1] + 1:
                raise ValueError(f"class {c!r}: {len(Xc)} examples for {X.shape[1]} features "
                                 f"(need at least {X.shape[1] + 2})")
            means.append(Xc.mean(axis=0))
            covs.append(np.cov(Xc, rowvar=False) + ridge_diag)
            counts.append(len(Xc))
        priors = (np.full(len(classes), 1.0 / len(classes)) if equal_priors
                  else np.asarray(counts, float) / sum(counts))
        names = feature_names or (COLOUR_FEATURES if X.shape[1] == len(COLOUR_FEATURES)
                                  else GREY_FEATURES)
        if len(names) != X.shape[1]:
            raise ValueError(f"{X.shape[1]} feature columns for {len(names)} feature names")
        model = cls(classes, np.array(means), np.array(covs), priors,
                    np.zeros((len(classes), 101)), np.zeros(len(classes)), ood_quantile,
                    tuple(names))
        d2 = model.mahalanobis2(X)
        held = None if groups is None else held_out_d2(X, y, classes, np.asarray(groups),
                                                       ridge_diag)
        for k, c in enumerate(classes):
            own = d2[y == c, k]
            out = held[k] if held is not None else leave_one_out_d2(own, counts[k])
            # in-sample distances scaled by how much further lumps lie from a normal fitted
            # without them (medians: one held-out lump off a near-constant feature must not
            # set the 99.5 % quantile, as it would with few lumps)
            inflation = max(1.0, float(np.median(out)) / max(float(np.median(own)), 1e-12))
            model.d2_quantiles[k] = inflation * np.percentile(own, np.arange(101))
            model.ood_threshold[k] = inflation * np.quantile(own, ood_quantile)
        return model

    def mahalanobis2(self, features: np.ndarray) -> np.ndarray:
        """(N, C) squared Mahalanobis distance of each row to each class."""
        X = np.atleast_2d(np.asarray(features, float))
        out = np.empty((X.shape[0], len(self.classes)))
        for k in range(len(self.classes)):
            d = X - self.means[k]
            out[:, k] = np.sum(d * np.linalg.solve(self.covariances[k], d.T).T, axis=1)
        return out

    def log_posteriors(self, features: np.ndarray, d2: np.ndarray | None = None) -> np.ndarray:
        """(N, C) log posterior probabilities."""
        d2 = self.mahalanobis2(features) if d2 is None else d2
        logdet = np.array([np.linalg.slogdet(c)[1] for c in self.covariances])
        out = np.log(self.priors) - 0.5 * (d2 + logdet)
        out -= out.max(axis=1, keepdims=True)
        out -= np.log(np.exp(out).sum(axis=1, keepdims=True))
        return out

    def typicality(self, d2: np.ndarray) -> np.ndarray:
        """(N, C) share of each class's training lumps further from it than these distances."""
        out = np.empty_like(d2)
        for k in range(len(self.classes)):
            out[:, k] = 1.0 - np.interp(d2[:, k], self.d2_quantiles[k], np.arange(101)) / 100.0
        return out

    def classify(self, features: np.ndarray) -> tuple[list[str], np.ndarray]:
        """Labels (a class, or ``unknown``) and scores (posterior, or typicality) per row."""
        d2 = self.mahalanobis2(features)
        logp = self.log_posteriors(features, d2)
        best = logp.argmax(axis=1)
        rows = np.arange(len(best))
        outside = np.all(d2 > self.ood_threshold, axis=1)
        nearest = np.argmin(d2 / self.ood_threshold, axis=1)
        labels = [UNKNOWN if o else self.classes[k] for o, k in zip(outside, best, strict=True)]
        scores = np.where(outside, self.typicality(d2)[rows, nearest], np.exp(logp[rows, best]))
        return labels, scores

    @property
    def uses_colour(self) -> bool:
        return uses_colour(self)

    def to_dict(self) -> dict:
        return {"format": MODEL_FORMAT, "kind": "gaussian-qda",
                "classes": list(self.classes), "feature_names": list(self.feature_names),
                "means": self.means.tolist(), "covariances": self.covariances.tolist(),
                "priors": self.priors.tolist(),
                "ood": {"quantile": self.ood_quantile,
                        "threshold_d2": self.ood_threshold.tolist(),
                        "d2_percentiles": self.d2_quantiles.tolist()},
                "training": self.training}

    @classmethod
    def from_dict(cls, d: dict) -> "GaussianClassifier":
        """A model from its JSON form (:meth:`to_dict`); ValueError naming the field for
        anything a model cannot hold (:func:`checked_model_fields`)."""
        f = checked_model_fields(d)
        return cls(f["classes"], f["means"], f["covariances"], f["priors"], f["d2_percentiles"],
                   f["threshold_d2"], f["quantile"], f["feature_names"], f["training"])

    def save(self, path) -> None:
        from calib.atomic import write_json_atomic
        write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path) -> "GaussianClassifier":
        """Read MODEL.json (UTF-8, a BOM allowed); ValueError for a file that is not a model."""
        from calib.session import parse_json_bytes, read_bytes
        return cls.from_dict(parse_json_bytes(read_bytes(Path(path)), str(path)))


def _strings(d: dict, key: str) -> tuple[str, ...]:
    value = d.get(key)
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ValueError(f"field {key!r}: expected a list of non-empty strings, got "
                         f"{_short(value)}")
    return tuple(value)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _numbers(d: dict, key: str, shape: tuple[int, ...], label: str | None = None) -> np.ndarray:
    """``d[key]`` as a finite float array of ``shape`` (JSON numbers only, no strings or
    booleans); ValueError naming ``label`` (default ``key``) otherwise."""
    label = label or key
    if key not in d:
        raise ValueError(f"field {label!r}: missing")
    try:
        raw = np.array(d[key], dtype=object)
    except ValueError:                 # ragged nesting
        raw = None
    if raw is None or raw.shape != shape:
        got = "ragged lists" if raw is None else f"shape {raw.shape}"
        raise ValueError(f"field {label!r}: expected {'×'.join(map(str, shape))} numbers, "
                         f"got {got}")
    flat = raw.ravel()
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat):
        bad = next(v for v in flat if not isinstance(v, (int, float)) or isinstance(v, bool))
        raise ValueError(f"field {label!r}: expected numbers, got {_short(bad)}")
    try:
        out = raw.astype(float)
    except OverflowError:              # an integer past the float range (10**400)
        raise ValueError(f"field {label!r}: a number beyond the float range") from None
    if not np.all(np.isfinite(out)):
        raise ValueError(f"field {label!r}: not finite")
    return out


def checked_model_fields(d) -> dict:
    """The fields of a saved :class:`GaussianClassifier`, checked: the format, features the
    detector computes, two or more distinct class names (not ``unknown``), finite arrays of the
    right shapes, symmetric positive-definite covariances, positive priors and thresholds,
    non-decreasing distance percentiles, an out-of-distribution quantile in (0, 1) and
    ``training`` an object if present. ValueError naming the field otherwise."""
    if not isinstance(d, dict):
        raise ValueError(f"expected a JSON object, got {type(d).__name__}")
    if d.get("format") != MODEL_FORMAT:
        raise ValueError(f"field 'format': not a {MODEL_FORMAT} model (format="
                         f"{_short(d.get('format'))}); retrain it with `sortcal train-classifier`")
    names = _strings(d, "feature_names")
    if names not in (GREY_FEATURES, COLOUR_FEATURES):
        raise ValueError(f"field 'feature_names': model features {names} are neither the "
                         f"detector's grey features {GREY_FEATURES} nor those followed by the "
                         f"colour features {COLOUR_FEATURE_NAMES}; retrain it with `sortcal "
                         "train-classifier`")
    classes = _strings(d, "classes")
    if len(classes) < 2 or len(set(classes)) < len(classes) or UNKNOWN in classes:
        raise ValueError(f"field 'classes': expected two or more distinct class names other "
                         f"than {UNKNOWN!r}, got {_short(list(classes))}")
    C, F = len(classes), len(names)
    out = {"classes": classes, "feature_names": names,
           "means": _numbers(d, "means", (C, F)),
           "covariances": _numbers(d, "covariances", (C, F, F)),
           "priors": _numbers(d, "priors", (C,))}
    for k, cov in enumerate(out["covariances"]):
        try:
            ok = np.allclose(cov, cov.T, rtol=1e-6, atol=0) and bool(np.linalg.cholesky(cov).size)
        except np.linalg.LinAlgError:
            ok = False
        if not ok:
            raise ValueError(f"field 'covariances': the covariance of class {classes[k]!r} is "
                             "not symmetric positive definite")
    if not np.all(out["priors"] > 0):
        raise ValueError("field 'priors': every prior must be > 0")
    ood = d.get("ood")
    if not isinstance(ood, dict):
        raise ValueError(f"field 'ood': expected an object, got {_short(ood)}")
    out["d2_percentiles"] = _numbers(ood, "d2_percentiles", (C, 101), "ood.d2_percentiles")
    out["threshold_d2"] = _numbers(ood, "threshold_d2", (C,), "ood.threshold_d2")
    q = ood.get("quantile")
    if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0 < q < 1:
        raise ValueError(f"field 'ood.quantile': expected a number in (0, 1), got {_short(q)}")
    out["quantile"] = float(q)
    if np.any(np.diff(out["d2_percentiles"], axis=1) < 0) or np.any(out["d2_percentiles"] < 0):
        raise ValueError("field 'ood.d2_percentiles': each class's percentiles must be ≥ 0 "
                         "and non-decreasing")
    if not np.all(out["threshold_d2"] > 0):
        raise ValueError("field 'ood.threshold_d2': every threshold must be > 0")
    training = d.get("training")
    if training is not None and not isinstance(training, dict):
        raise ValueError(f"field 'training': expected an object, got {_short(training)}")
    out["training"] = dict(training or {})
    return out


def leave_one_out_d2(d2: np.ndarray, n: int) -> np.ndarray:
    """Squared Mahalanobis distances of a class's ``n`` training lumps to the normal fitted
    *without* each of them (exact, Sherman–Morrison), from their distances ``d2`` to the normal
    fitted with them. The out-of-distribution quantiles come from these: distances of lumps
    to a normal they helped fit are too small (with 10 features and 100 lumps, a held-out
    lump is ≈ 20 % further), so in-sample quantiles called too many new lumps ``unknown``."""
    d2 = np.asarray(d2, float)
    m = n - 1.0
    return (n / m) ** 2 * (n - 2.0) / m * d2 / np.maximum(1.0 - n * d2 / m ** 2, 1e-12)


def held_out_d2(X: np.ndarray, y: np.ndarray, classes, groups: np.ndarray,
                ridge_diag: np.ndarray, folds: int = 5) -> list[np.ndarray] | None:
    """Per class, the squared Mahalanobis distances of its lumps to its normal fitted on the
    other groups' lumps (groups split into ``folds`` folds, fixed seed); None when there are
    fewer than 3 groups or a fold leaves a class fewer than 3 × (F + 1) lumps (a covariance
    fitted on fewer is so unsure that its held-out distances say more about it than about
    the data; leave-one-out distances are used then)."""
    unique = np.unique(groups)
    if len(unique) < 3:
        return None
    order = np.random.default_rng(0).permutation(len(unique))
    fold = (order % folds)[np.searchsorted(unique, groups)]
    out: list[list[np.ndarray]] = [[] for _ in classes]
    for f in range(min(folds, len(unique))):
        test = fold == f
        for k, c in enumerate(classes):
            train, held = ~test & (y == c), test & (y == c)
            if train.sum() < 3 * (X.shape[1] + 1):
                return None
            d = X[held] - X[train].mean(axis=0)
            cov = np.cov(X[train], rowvar=False) + ridge_diag
            out[k].append(np.sum(d * np.linalg.solve(cov, d.T).T, axis=1))
    return [np.concatenate(o) for o in out]


class FeatureMismatch(ValueError):
    """The image does not carry what the model's features need (a colour model, a grey image)."""


def uses_colour(classifier) -> bool:
    """True if ``classifier`` (anything with ``classify``) was trained with colour features."""
    return tuple(getattr(classifier, "feature_names", GREY_FEATURES)) == COLOUR_FEATURES


def lump_features(image: np.ndarray, lumps, colour: bool) -> np.ndarray:
    """(N, F) features of lumps detected in ``image``: the detector's own (grey), followed by
    :data:`perception.colour.COLOUR_FEATURE_NAMES` when ``colour`` (``image`` must then be
    BGR (H, W, 3); :class:`FeatureMismatch` otherwise)."""
    grey = np.array([d.features for d in lumps], float).reshape(-1, len(GREY_FEATURES))
    if not colour:
        return grey
    from perception.colour import detected_colour_features, is_colour
    if not is_colour(image):
        raise FeatureMismatch("the model uses colour features and the image is grey: use a "
                              "model trained on grey images (or the built-in one), or colour "
                              "images")
    return np.hstack([grey, detected_colour_features(image, lumps)])


def classify_lumps(image: np.ndarray, lumps, classifier) -> None:
    """Set ``cls`` and ``score`` of each of ``lumps`` (detected on the grey of ``image``, grey
    (H, W) or BGR (H, W, 3)) with the features ``classifier`` was trained on. A grey model on
    a colour image uses the grey features only (logged once per call)."""
    if not lumps:
        return
    colour = uses_colour(classifier)
    if not colour and image.ndim == 3:
        log.info("classifier uses grey features only: the image's colour is not used")
    labels, scores = classifier.classify(lump_features(image, lumps, colour))
    for lump, label, score in zip(lumps, labels, scores, strict=False):
        lump.cls, lump.score = str(label), float(score)


def default_classifier() -> GaussianClassifier:
    """The model trained on rendered frames (see the module docstring)."""
    if not DEFAULT_MODEL_PATH.exists():
        raise FileNotFoundError(f"{DEFAULT_MODEL_PATH} missing: run "
                                "`python -m studies.bench.perception train-classifier`")
    return GaussianClassifier.load(DEFAULT_MODEL_PATH)


def load_classifier(spec: str) -> LumpClassifier:
    """A classifier from ``path/to/model.json`` or ``package.module:attribute`` (an object
    with ``classify``, or a callable returning one). Raises ValueError if unusable."""
    if spec.endswith(".json") or Path(spec).is_file():
        try:
            return GaussianClassifier.load(spec)
        except ValueError as exc:             # InputError (unreadable, not JSON) included
            reason = getattr(exc, "reason", None) or str(exc)
            raise ValueError(f"not a usable classifier model: {reason}") from exc
    module_name, sep, attr = spec.partition(":")
    if not sep or not attr:
        raise ValueError(f"classifier {spec!r}: expected MODEL.json or module:attribute")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot import classifier {spec!r}: {exc}") from exc
    if not hasattr(obj, "classify") and callable(obj):
        try:
            obj = obj()
        except Exception as exc:  # noqa: BLE001  (a factory of any module: 'json:loads')
            raise ValueError(f"classifier {spec!r}: calling it gave {type(exc).__name__}: "
                             f"{exc}") from exc
    if not hasattr(obj, "classify"):
        raise ValueError(f"classifier {spec!r} has no classify(features) method")
    return obj
