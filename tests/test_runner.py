"""The shared identify layer's choices: the ladder's parsimony rule."""

from dataclasses import dataclass

import numpy as np
import pytest

from tmscal.identify import evaluate as E
from tmscal.identify.pieces import Piece, Roles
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


def test_validation_windows_cut_each_piece_and_pool_to_the_piece_rmse():
    assert [(w.start, w.stop) for w in E.blocks(80, 1)] == [(i * 10, i * 10 + 10) for i in range(8)]
    assert len(E.blocks(80, 3)) == 3 and len(E.blocks(80, 8)) == 1 and len(E.blocks(12, 1)) == 2
    rng = np.random.default_rng(0)
    roles = Roles(["T"], ["u"], [], [])
    pieces = [Piece(f"p{i}", {}, np.arange(80.0), rng.normal(size=(80, 1)), np.zeros((80, 1)), np.zeros((80, 0)),
                    np.zeros((80, 0))) for i in range(2)]
    runs = [E.FreeRun("p0", "ok", x=np.zeros((80, 1)), y=np.zeros((80, 0))), E.FreeRun("p1", "diverged")]
    err = E.errors(pieces, runs, E.Judge(roles, {"T": "K", "u": "1"}))
    assert err.block_rmse.shape == (8, 1) and np.isnan(err.block_rmse[4:]).all()
    # four equal windows of the piece that ran: their mean square is the piece's
    assert np.mean(err.block_rmse[:4] ** 2) == pytest.approx(err.case_rmse[0, 0] ** 2)
    np.testing.assert_allclose(E.block_scores(err, {"T": 2.0})[:4], err.block_rmse[:4, 0] / 2.0)
