"""Confusion counts of figure 4.5 and calibration."""

from __future__ import annotations

import math

import pytest
import torch

from safelearn.chance import ChanceConstraint
from safelearn.metrics import Calibration, Confusion, model_error


def test_confusion_counts_and_normalisations():
    admit = torch.tensor([1, 1, 0, 0, 0, 1], dtype=torch.bool)
    safe = torch.tensor([1, 0, 1, 0, 0, 1], dtype=torch.bool)
    conf = Confusion.of(admit, safe)
    assert conf == Confusion(reject_safe=1, reject_unsafe=2, admit_unsafe=1, admit_safe=2)
    pct = conf.percent_of_all()
    assert math.isclose(sum(pct.values()), 100.0)
    assert math.isclose(pct["admit_safe"], 100 * 2 / 6)
    ratio = conf.per_class()
    assert math.isclose(ratio["admit_safe"] + ratio["reject_safe"], 1.0)
    assert math.isclose(ratio["admit_unsafe"], 1 / 3)


def test_empty_class_gives_nan_ratio_and_shape_mismatch_raises():
    conf = Confusion.of(torch.tensor([True, False]), torch.tensor([True, True]))
    assert math.isnan(conf.per_class()["admit_unsafe"])
    with pytest.raises(ValueError, match="same shape"):
        Confusion.of(torch.ones(3, dtype=torch.bool), torch.ones(2, dtype=torch.bool))


def test_calibration_counts_admitted_violations():
    admit = torch.tensor([True, True, True, False])
    cbc = torch.tensor([0.5, 0.05, 0.2, -1.0])
    cal = Calibration.of(admit, cbc, ChanceConstraint(0.95, 0.1))
    assert (cal.n_admitted, cal.n_violations) == (3, 1)
    assert math.isclose(cal.rate, 1 / 3) and math.isclose(cal.allowed, 0.05)


def test_a_true_cbc_exactly_at_zeta_is_a_violation():
    # (3.4) claims CBC > zeta; a pair with CBC == zeta does not satisfy it.
    cal = Calibration.of(torch.tensor([True, True]), torch.tensor([0.1, 0.3]), ChanceConstraint(0.95, 0.1))
    assert (cal.n_admitted, cal.n_violations) == (2, 1)


def test_each_class_share_is_over_its_own_class():
    """Figure 4.6: each outcome over its class, checked against the class means of the boolean labels."""
    gen = torch.Generator().manual_seed(0)
    admit = torch.rand(200, generator=gen) < 0.6
    safe = torch.rand(200, generator=gen) < 0.3  # unequal classes, so a share over the wrong class shows
    ratio = Confusion.of(admit, safe).per_class()
    assert math.isclose(ratio["admit_safe"], float(admit[safe].double().mean()))
    assert math.isclose(ratio["reject_safe"], float((~admit[safe]).double().mean()))
    assert math.isclose(ratio["admit_unsafe"], float(admit[~safe].double().mean()))
    assert math.isclose(ratio["reject_unsafe"], float((~admit[~safe]).double().mean()))


def test_model_error_is_the_root_mean_square_error():
    mean = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    truth = mean + torch.tensor([[3.0, -4.0], [0.0, 0.0]], dtype=torch.float64)
    assert math.isclose(model_error(mean, truth), math.sqrt((9.0 + 16.0) / 4))
