"""The class vote by box size, shared by the network stage (``rcv.detect``: each lifted box's
class) and the passes that vote again once they changed a box's size (``ground``, ``bars``,
``round``). Not a pass: no list runs it. Sizes in metres, table frame."""

from __future__ import annotations

import numpy as np


#: vote every class gets, so a box whose size fits only a class no view named can still take it
VOTE_FLOOR = 0.05


#: weight of the size prior's log likelihood against the log of the summed votes. Measured with
#: ``pick_pair`` (seed 998 / 999 / 997, objects >= 90 % visible, IoU / AP@0.25): 1: 0.716 / 0.930,
#: 0.676 / 0.914, 0.773 / 0.961; 0.7: 0.716 / 0.930, 0.693 / 0.936, 0.773 / 0.961; 0.5: 0.715 /
#: 0.928, 0.693 / 0.939, 0.773 / 0.963 (half hidden on seed 998: 0.361 -> 0.418). Once the crop
#: classifier joined the vote, the full prior overruled it too often (a slightly thick pen's box
#: reads as a screw's)
SIZE_WEIGHT = 0.5


def class_scores(votes: np.ndarray, size: np.ndarray | None, prior: dict, classes: list[str]) -> np.ndarray:
    """Log score per class (len(classes),) of one object: the log of its summed view votes plus
    ``VOTE_FLOOR``, plus ``SIZE_WEIGHT`` times how its box size ``size`` (3,) metres fits each
    class's training sizes (``size_log_likelihood``; skipped without a box or a prior)."""
    score = np.log(np.asarray(votes, float) + VOTE_FLOOR)
    if size is not None and prior:
        score = score + SIZE_WEIGHT * size_log_likelihood(size, prior, classes)
    return score


def voted_class(model, votes: np.ndarray, size: np.ndarray | None, prior: dict | None = None) -> str:
    """The class name ``class_scores`` ranks first for ``votes`` and a box of ``size`` (3,)
    metres, with ``model``'s size prior (or ``prior``)."""
    prior = model.size_prior if prior is None else prior
    return model.classes[int(np.argmax(class_scores(votes, size, prior, model.classes)))]


def class_mean_sorted(model, category: str) -> np.ndarray:
    """The mean box size (3,) metres of ``category`` in ``model``'s size prior, large to small."""
    return np.sort(np.exp(np.asarray(model.size_prior[category]["log_mean"], float)))[::-1]

#: spread (log size) added to each class's own when a lifted box's size is compared with it.
#: Tuned on 60 held-out scenes of seed 998 (objects >= 90 % visible, mean IoU / AP@0.25):
#: no prior 0.556 / 0.676; 0.08: 0.606 / 0.770; 0.11: 0.604 / 0.758; 0.15: 0.604 / 0.758;
#: 0.25: 0.588 / 0.730; 0.4: 0.588 / 0.729 (docs/rcv.md)
SIZE_SIGMA = 0.1


#: absolute error (metres) of a lifted box's sides, added to the size prior's spread in log
#: units relative to each class's mean size: the cross views are rendered at 2 mm per pixel and
#: their boxes are a few pixels off, which is a large share of a pen's 12 mm but not of a box's
#: 200 mm. Measured on 60 held-out scenes of seed 998 (objects >= 90 % visible, IoU / AP@0.25,
#: with ``pick_pair``): 0 mm 0.720 / 0.922; 5 mm 0.724 / 0.935
SIZE_ABS_M = 0.005


#: the spread of sides shorter than the class's mean is this many times wider: a box lifted from
#: partly hidden points falls short of the object more often than it overshoots it. Measured
#: (seed 998 / 999 / 997, IoU / AP@0.25 of objects >= 90 % visible; half hidden): 1: 0.715 / 0.928,
#: 0.693 / 0.939, 0.773 / 0.963; 0.325 / 0.418, 0.474 / 0.600, 0.494 / 0.668. 1.5: 0.717 / 0.939,
#: 0.693 / 0.932, 0.764 / 0.949; 0.356 / 0.471, 0.572 / 0.760, 0.501 / 0.719. 2: 0.712 / 0.939,
#: 0.680 / 0.922, 0.762 / 0.889; 0.410 / 0.615, 0.606 / 0.827, 0.501 / 0.705
SIZE_SHORT_FACTOR = 1.5


def size_log_likelihood(size: np.ndarray, prior: dict, classes: list[str]) -> np.ndarray:
    """How well a box of ``size`` (3,) metres fits each class's training sizes (``prior``, see
    ``rcv.labels.size_prior``): the log of a Gaussian on the log of the sizes sorted large to
    small, with the class's spread widened by ``SIZE_SIGMA`` and by ``SIZE_ABS_M`` relative to its
    mean size, and by ``SIZE_SHORT_FACTOR`` for sides shorter than the mean. (len(classes),); 0 for a class without a prior. Vectorised over classes."""
    L = np.log(np.sort(np.maximum(np.asarray(size, float), 1e-4))[::-1])
    has = np.array([c in prior for c in classes])
    mu = np.array([prior[c]["log_mean"] if c in prior else [0.0] * 3 for c in classes])
    sd = np.array([prior[c]["log_std"] if c in prior else [0.0] * 3 for c in classes])
    var = sd ** 2 + SIZE_SIGMA ** 2 + (SIZE_ABS_M / np.exp(mu)) ** 2
    var = np.where(L[None] < mu, var * SIZE_SHORT_FACTOR ** 2, var)
    ll = -0.5 * np.sum((L[None] - mu) ** 2 / var, axis=1)
    return np.where(has, ll, 0.0)
