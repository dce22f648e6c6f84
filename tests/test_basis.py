"""Bases and abstractions against their closed forms."""

import itertools
import math

import pytest
import torch

from cst_torchrl.basis import Abstraction, FourierBasis, Model, PolynomialBasis, make_basis


def test_fourier_counts_and_values():
    assert FourierBasis(4, 1).num_features == 16
    assert FourierBasis(4, 3).num_features == 256
    assert FourierBasis(4, 5).num_features == 1296
    x = torch.tensor([[0.3, 0.7]], dtype=torch.float64)
    phi = FourierBasis(2, 2)(x)[0]
    expected = [math.cos(math.pi * (c0 * 0.3 + c1 * 0.7)) for c0, c1 in itertools.product(range(3), repeat=2)]
    torch.testing.assert_close(phi, torch.tensor(expected, dtype=torch.float64))


def test_fourier_step_scales_are_inverse_norms():
    b = FourierBasis(2, 1)
    # c = (0,0), (0,1), (1,0), (1,1)
    torch.testing.assert_close(b.step_scales(), torch.tensor([1.0, 1.0, 1.0, 1 / math.sqrt(2)], dtype=torch.float64))


def test_polynomial_monomials():
    b = PolynomialBasis(2, 2)
    assert b.num_features == 6  # 1, x, y, x^2, xy, y^2
    x = torch.tensor([[2.0, 3.0]], dtype=torch.float64)
    assert sorted(b(x)[0].tolist()) == sorted([1.0, 2.0, 3.0, 4.0, 6.0, 9.0])


def test_abstraction_scales_and_clips():
    a = Abstraction("v", columns=(2, 0), low=(-1.0, 0.0), high=(1.0, 2.0))
    obs = torch.tensor([[1.0, 9.0, 0.0], [4.0, 9.0, -3.0]])
    torch.testing.assert_close(a(obs), torch.tensor([[0.5, 0.5], [0.0, 1.0]]))


def test_abstraction_errors():
    with pytest.raises(ValueError, match="differ in length"):
        Abstraction("a", (0, 1), (0.0,), (1.0, 1.0))
    with pytest.raises(ValueError, match="high must exceed"):
        Abstraction("a", (0,), (1.0,), (1.0,))
    with pytest.raises(ValueError, match="reads column 5"):
        Abstraction("a", (5,), (0.0,), (1.0,))(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="unknown basis"):
        make_basis("wavelet", 1, 1)


def test_model_features_and_dims():
    a = Abstraction.from_dict({"name": "xy", "columns": [0, 1], "low": [0, 0], "high": [1, 1]})
    m = Model.fourier(a, 1)
    assert m.num_features == 4 and m.name == "xy"
    assert m.features(torch.zeros(5, 3)).shape == (5, 4)
    with pytest.raises(ValueError, match="basis is 1-D"):
        Model(a, FourierBasis(1, 1))


def test_a_basis_or_a_learner_too_large_is_refused_in_one_line_before_any_allocation():
    import os

    from cst_torchrl.learners import LinearQ

    with pytest.raises(ValueError, match=r"FourierBasis\(dim=100, order=9\): even its order-1 pairwise basis has 5,051 "):
        FourierBasis(100, 9)  # the budget rule finds no basis within FEATURE_BUDGET
    assert FourierBasis(8, 9).num_features == 1 + 8 * 9 + 28 * 81  # pairwise: within the budget
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    runs = memory // (4 * 5 * 65536 * 4) + 1  # float32 weights of more than the machine's memory
    with pytest.raises(ValueError, match=r"LinearQ weights .* a basis of 65,536 features\) take .* GiB, more than half"):
        LinearQ(runs, 5, 65536, 4)
