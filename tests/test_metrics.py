"""Metric functions against values computed by hand on fixed data and against scikit-learn."""

import math

import numpy as np
import pytest
from sklearn import metrics as sklearn_metrics

from server.learn import metrics as M

Y = np.array([0.1, -0.2, 0.0, 0.3])
P = np.array([0.2, -0.2, -0.1, 0.1])
# residuals y - p: -0.1, 0, 0.1, 0.2 ; |r| = 0.1, 0, 0.1, 0.2


def test_mae_rmse_medae_by_hand() -> None:
    assert M.mae(Y, P) == pytest.approx(0.4 / 4)
    assert M.rmse(Y, P) == pytest.approx(math.sqrt((0.01 + 0 + 0.01 + 0.04) / 4))
    assert M.medae(Y, P) == pytest.approx(0.1)  # median of 0, 0.1, 0.1, 0.2


def test_explained_variance_by_hand() -> None:
    # Var(y): mean 0.05, deviations 0.05,-0.25,-0.05,0.25 -> (0.0025+0.0625+0.0025+0.0625)/4 = 0.0325
    # Var(r): r = -0.1,0,0.1,0.2, mean 0.05, dev -0.15,-0.05,0.05,0.15 -> (0.0225+0.0025+0.0025+0.0225)/4 = 0.0125
    assert M.explained_variance(Y, P) == pytest.approx(1 - 0.0125 / 0.0325)
    # a constant offset is fully "explained" (unlike R^2)
    assert M.explained_variance(Y, Y + 0.5) == pytest.approx(1.0)
    assert M.explained_variance(np.ones(3), np.ones(3)) == 1.0
    assert M.explained_variance(np.ones(3), np.array([1.0, 2.0, 3.0])) == 0.0


def test_r2_by_hand() -> None:
    # sum of squared residuals 0.01 + 0 + 0.01 + 0.04 = 0.06; sum of squares about the mean 4 * 0.0325 = 0.13
    assert M.r2(Y, P) == pytest.approx(1 - 0.06 / 0.13)
    # a constant offset is error for R^2: 1 - 4 * 0.25 / 0.13 < 0, while explained variance calls it perfect
    assert M.r2(Y, Y + 0.5) == pytest.approx(1 - 1.0 / 0.13)
    assert M.r2(Y, Y) == 1.0
    assert M.r2(Y, np.full(4, Y.mean())) == pytest.approx(0.0)  # predicting the mean scores 0
    assert M.r2(np.ones(3), np.ones(3)) == 1.0
    assert M.r2(np.ones(3), np.array([1.0, 2.0, 3.0])) == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_vs_and_explained_variance_match_scikit_learn(seed: int) -> None:
    """VS is sklearn's r2_score and the explained-variance column its explained_variance_score, also
    on labels like the paper's (variance about 0.008) with a constant bias such as ablation causes."""
    rng = np.random.default_rng(seed)
    y = rng.choice(np.round(np.arange(-0.3, 0.31, 0.1), 1), size=200, p=[0.05, 0.05, 0.1, 0.6, 0.1, 0.05, 0.05])
    pred = y + rng.normal(0, 0.03, size=y.size) + (0.05 if seed % 2 else 0.0)
    m = M.regression_metrics(y, pred)
    assert m["vs_r2"] == pytest.approx(sklearn_metrics.r2_score(y, pred), abs=1e-12)
    assert m["explained_variance"] == pytest.approx(sklearn_metrics.explained_variance_score(y, pred), abs=1e-12)
    assert m["mae"] == pytest.approx(sklearn_metrics.mean_absolute_error(y, pred), abs=1e-12)
    assert m["medae"] == pytest.approx(sklearn_metrics.median_absolute_error(y, pred), abs=1e-12)
    assert m["rmse"] == pytest.approx(np.sqrt(sklearn_metrics.mean_squared_error(y, pred)), abs=1e-12)
    if seed % 2:  # the bias is hidden from explained variance, not from R^2
        assert m["explained_variance"] - m["vs_r2"] > 0.1
    for yt, yp in ((np.ones(3), np.ones(3)), (np.ones(3), np.array([1.0, 2.0, 3.0]))):  # constant targets
        assert M.r2(yt, yp) == sklearn_metrics.r2_score(yt, yp)
        assert M.explained_variance(yt, yp) == sklearn_metrics.explained_variance_score(yt, yp)


def test_regression_metrics_names_vs_as_r2() -> None:
    m = M.regression_metrics(Y, P)
    assert set(m) == {*M.METRIC_KEYS, "n"} and "variance_score" not in m
    assert m["vs_r2"] == M.r2(Y, P) and m["explained_variance"] == M.explained_variance(Y, P)
    assert M.scoring_version({}) == 1 and M.scoring_version({"scoring": {"version": M.SCORING_VERSION}}) == 2


def test_quantize_and_confusion() -> None:
    assert M.quantize(np.array([-0.31, -0.14, 0.04, 0.26, 0.9])).tolist() == [0, 2, 3, 6, 6]
    cm = M.confusion_matrix(Y, P)
    assert sum(map(sum, cm)) == 4
    assert cm[4][5] == 1  # 0.1 predicted 0.2
    assert cm[1][1] == 1  # -0.2 predicted -0.2
    assert cm[3][2] == 1  # 0 predicted -0.1
    assert cm[6][4] == 1  # 0.3 predicted 0.1
    assert M.quantized_accuracy(Y, P) == pytest.approx(0.25)


def test_per_level() -> None:
    rows = {r["level"]: r for r in M.per_level(Y, P)}
    assert rows[0.3]["n"] == 1 and rows[0.3]["mae"] == pytest.approx(0.2) and rows[0.3]["bias"] == pytest.approx(-0.2)
    assert rows[-0.3]["n"] == 0 and rows[-0.3]["mae"] is None
    assert rows[-0.2]["accuracy"] == 1.0


def test_huber_matches_definition() -> None:
    y, p = np.array([0.0, 0.0]), np.array([0.5, 3.0])
    assert M.huber(y, p) == pytest.approx((0.5 * 0.25 + (3.0 - 0.5)) / 2)


def test_bad_input() -> None:
    with pytest.raises(ValueError):
        M.mae(np.array([]), np.array([]))
    with pytest.raises(ValueError):
        M.rmse(np.zeros(2), np.zeros(3))
