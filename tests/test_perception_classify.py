"""Coal/gangue classifier: the QDA itself, the shipped model, plug-ins."""
import numpy as np
import pytest

from perception.classify import GaussianClassifier, default_classifier, load_classifier
from perception.evaluate import labelled_features, precision_recall


def test_qda_separates_two_gaussians_and_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.normal([0, 0, 0, 0], 1.0, (300, 4))
    b = rng.normal([3, 0, 0, 0], [1.0, 2.0, 1.0, 1.0], (300, 4))
    clf = GaussianClassifier.fit(np.vstack([a, b]), ["a"] * 300 + ["b"] * 300)
    test = rng.normal([0, 0, 0, 0], 1.0, (1000, 4))
    labels, scores = clf.classify(test)
    # Bayes error for these classes is ≈ 7 %; the fitted rule must be close to it
    assert np.mean(np.array(labels) == "a") > 0.88
    assert np.all((scores >= 0.5) & (scores <= 1.0))
    path = tmp_path / "m.json"
    clf.save(path)
    again = GaussianClassifier.load(path)
    np.testing.assert_allclose(again.classify(test)[1], scores)


def test_fit_needs_two_classes():
    with pytest.raises(ValueError):
        GaussianClassifier.fit(np.zeros((10, 4)), ["coal"] * 10)


def test_default_model_precision_recall_on_unseen_frames():
    X, y, _ = labelled_features(range(200, 225))       # training used seeds 1000…
    labels, _ = default_classifier().classify(X)
    assert len(y) >= 150
    for cls in ("coal", "gangue"):
        precision, recall = precision_recall(y, labels, cls)
        assert precision >= 0.85 and recall >= 0.85, (cls, precision, recall)


class _Always:
    def classify(self, features):
        return ["coal"] * len(features), np.ones(len(features))


def make_always():
    return _Always()


def test_load_classifier_from_module_attribute():
    clf = load_classifier("tests.test_perception_classify:make_always")
    assert clf.classify(np.zeros((3, 4)))[0] == ["coal"] * 3
    with pytest.raises(ValueError):
        load_classifier("no_such_module_xyz:thing")
    with pytest.raises(ValueError):
        load_classifier("not-a-spec")
