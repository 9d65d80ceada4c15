"""The shared identify layer's choices: the ladder's parsimony rule."""

from dataclasses import dataclass

from tmscal.identify.runner import LADDER_TOLERANCE, _parsimonious


@dataclass
class Cand:
    key: tuple


def test_the_smallest_rung_within_the_tolerance_of_the_best_wins():
    best, near_small, far_small, diverging = Cand((0, 0.100, 9)), Cand((0, 0.104, 3)), Cand((0, 0.120, 2)), Cand((1, 0.05, 1))
    i, c = _parsimonious([(0, best), (1, near_small), (2, far_small), (3, diverging)])
    assert LADDER_TOLERANCE == 0.05 and (i, c) == (1, near_small)
    i, c = _parsimonious([(0, best), (2, far_small)])
    assert c is best  # 20 % worse is not noise
    i, c = _parsimonious([(0, diverging), (1, Cand((1, 0.051, 5)))])
    assert c is diverging  # among equally diverging candidates too
