"""Coal/gangue classification of detected lumps from grey-level and texture features.

A classifier is any object with ``classify(features) -> (labels, scores)``: ``features`` is
(N, F) float with columns :data:`perception.lumps.FEATURE_NAMES`, ``labels`` a list of N class
names, ``scores`` (N,) floats (here: the posterior probability of the label given). Plug in
another one by passing it to :func:`perception.lumps.detect_lumps`, or on the command line
with ``--classifier module:attribute`` (an object, or a callable returning one) or
``--classifier model.json`` (a saved :class:`GaussianClassifier`).

The default model, :func:`default_classifier`, is a :class:`GaussianClassifier` trained on
rendered frames by ``python -m studies.bench.perception train-classifier`` and stored in
``perception/models/lump_classifier.json``. It knows only what the renderer draws: retrain it
on labelled images from the real belt before trusting it there.
"""
from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from perception.lumps import FEATURE_NAMES

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "lump_classifier.json"
MODEL_FORMAT = "sortcal-lump-classifier/1"


class LumpClassifier(Protocol):
    def classify(self, features: np.ndarray) -> tuple[list[str], np.ndarray]:
        ...


@dataclass
class GaussianClassifier:
    """Quadratic discriminant analysis: one multivariate normal per class.

    ``means`` (C, F), ``covariances`` (C, F, F), ``priors`` (C,); features are used as they
    come (QDA does not depend on their scale).
    """

    classes: tuple[str, ...]
    means: np.ndarray
    covariances: np.ndarray
    priors: np.ndarray
    feature_names: tuple[str, ...] = FEATURE_NAMES

    @classmethod
    def fit(cls, features: np.ndarray, labels: Sequence[str], *, equal_priors: bool = True,
            ridge: float = 1e-6) -> "GaussianClassifier":
        """Fit on (N, F) features and N labels. ``ridge`` × the mean feature variance is
        added to each covariance diagonal to keep it invertible."""
        X = np.asarray(features, float)
        y = np.asarray(labels)
        classes = tuple(sorted(set(y.tolist())))
        if len(classes) < 2:
            raise ValueError("need examples of at least two classes")
        scale = ridge * float(np.mean(np.var(X, axis=0)) or 1.0)
        means, covs, counts = [], [], []
        for c in classes:
            Xc = X[y == c]
            if len(Xc) <= X.shape[1]:
                raise ValueError(f"class {c!r}: {len(Xc)} examples for {X.shape[1]} features")
            means.append(Xc.mean(axis=0))
            covs.append(np.cov(Xc, rowvar=False) + scale * np.eye(X.shape[1]))
            counts.append(len(Xc))
        priors = (np.full(len(classes), 1.0 / len(classes)) if equal_priors
                  else np.asarray(counts, float) / sum(counts))
        return cls(classes, np.array(means), np.array(covs), priors)

    def log_posteriors(self, features: np.ndarray) -> np.ndarray:
        """(N, C) log posterior probabilities."""
        X = np.atleast_2d(np.asarray(features, float))
        out = np.empty((X.shape[0], len(self.classes)))
        for k in range(len(self.classes)):
            d = X - self.means[k]
            cov = self.covariances[k]
            sol = np.linalg.solve(cov, d.T).T
            _, logdet = np.linalg.slogdet(cov)
            out[:, k] = np.log(self.priors[k]) - 0.5 * (np.sum(d * sol, axis=1) + logdet)
        out -= out.max(axis=1, keepdims=True)
        out -= np.log(np.exp(out).sum(axis=1, keepdims=True))
        return out

    def classify(self, features: np.ndarray) -> tuple[list[str], np.ndarray]:
        logp = self.log_posteriors(features)
        best = logp.argmax(axis=1)
        return [self.classes[k] for k in best], np.exp(logp[np.arange(len(best)), best])

    def to_dict(self) -> dict:
        return {"format": MODEL_FORMAT, "kind": "gaussian-qda",
                "classes": list(self.classes), "feature_names": list(self.feature_names),
                "means": self.means.tolist(), "covariances": self.covariances.tolist(),
                "priors": self.priors.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "GaussianClassifier":
        if d.get("format") != MODEL_FORMAT:
            raise ValueError(f"not a {MODEL_FORMAT} model (format={d.get('format')!r})")
        names = tuple(d["feature_names"])
        if names != FEATURE_NAMES:
            raise ValueError(f"model features {names} differ from the detector's {FEATURE_NAMES}")
        return cls(tuple(d["classes"]), np.asarray(d["means"], float),
                   np.asarray(d["covariances"], float), np.asarray(d["priors"], float), names)

    def save(self, path) -> None:
        from calib.atomic import write_json_atomic
        write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path) -> "GaussianClassifier":
        return cls.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))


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
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read classifier model {spec}: {exc}") from exc
    module_name, sep, attr = spec.partition(":")
    if not sep or not attr:
        raise ValueError(f"classifier {spec!r}: expected MODEL.json or module:attribute")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot import classifier {spec!r}: {exc}") from exc
    if not hasattr(obj, "classify") and callable(obj):
        obj = obj()
    if not hasattr(obj, "classify"):
        raise ValueError(f"classifier {spec!r} has no classify(features) method")
    return obj
