"""Coal/gangue classifier: the QDA itself, the shipped model, plug-ins."""
import json

import numpy as np
import pytest

from perception.classify import UNKNOWN, GaussianClassifier, default_classifier, load_classifier
from perception.evaluate import background_features, labelled_features, precision_recall


def test_qda_separates_two_gaussians_and_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.normal([0, 0, 0, 0, 0, 0], 1.0, (300, 6))
    b = rng.normal([3, 0, 0, 0, 0, 0], [1.0, 2.0, 1.0, 1.0, 1.0, 1.0], (300, 6))
    clf = GaussianClassifier.fit(np.vstack([a, b]), ["a"] * 300 + ["b"] * 300)
    test = rng.normal([0, 0, 0, 0, 0, 0], 1.0, (1000, 6))
    labels, scores = clf.classify(test)
    # Bayes error for these classes is ≈ 7 %; the fitted rule must be close to it
    assert np.mean(np.array(labels) == "a") > 0.86
    assert np.mean(np.array(labels) == UNKNOWN) < 0.02
    known = np.array(labels) != UNKNOWN
    assert np.all((scores[known] >= 0.5) & (scores[known] <= 1.0))
    path = tmp_path / "m.json"
    clf.save(path)
    again = GaussianClassifier.load(path)
    np.testing.assert_allclose(again.classify(test)[1], scores)


def test_far_away_regions_are_unknown_not_confident():
    rng = np.random.default_rng(2)
    a = rng.normal(0.0, 1.0, (400, 6))
    b = rng.normal(4.0, 1.0, (400, 6))
    clf = GaussianClassifier.fit(np.vstack([a, b]), ["a"] * 400 + ["b"] * 400)
    far = rng.normal(-12.0, 1.0, (200, 6))            # QDA alone would call these "a" at ≈ 1.0
    labels, scores = clf.classify(far)
    assert all(label == UNKNOWN for label in labels)
    assert np.all(scores < 0.01)                       # typicality, not a posterior
    held_out = rng.normal(0.0, 1.0, (2000, 6))
    assert np.mean(np.array(clf.classify(held_out)[0]) == UNKNOWN) < 0.02


def test_fit_needs_two_classes_and_enough_examples():
    with pytest.raises(ValueError):
        GaussianClassifier.fit(np.zeros((10, 6)), ["coal"] * 10)
    with pytest.raises(ValueError):
        GaussianClassifier.fit(np.random.default_rng(0).normal(size=(10, 6)),
                               ["coal"] * 5 + ["gangue"] * 5)


def test_old_model_format_is_refused_with_a_hint(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"format": "sortcal-lump-classifier/1"}))
    with pytest.raises(ValueError, match="retrain"):
        load_classifier(str(path))


def test_default_model_on_unseen_frames_of_every_condition():
    X, y, _, _ = labelled_features(range(200, 206), conditions=("default", "uneven", "dark"))
    labels, _ = default_classifier().classify(X)      # training used seeds 1000…
    assert len(y) >= 100
    assert np.mean(np.array(labels) == np.array(y)) >= 0.85
    for cls in ("coal", "gangue"):
        precision, recall = precision_recall(y, labels, cls)
        assert precision >= 0.8 and recall >= 0.8, (cls, precision, recall)
    belt = background_features(range(200, 203), ("default", "uneven", "dark"))
    assert np.mean(np.array(default_classifier().classify(belt)[0]) == UNKNOWN) >= 0.95


class _Always:
    def classify(self, features):
        return ["coal"] * len(features), np.ones(len(features))


def make_always():
    return _Always()


def test_load_classifier_from_module_attribute():
    clf = load_classifier("tests.test_perception_classify:make_always")
    assert clf.classify(np.zeros((3, 6)))[0] == ["coal"] * 3
    with pytest.raises(ValueError):
        load_classifier("no_such_module_xyz:thing")
    with pytest.raises(ValueError):
        load_classifier("not-a-spec")
