"""The feature budget (basis.fourier_plan, issue 24): the limited-coupling coefficient set against a
brute-force enumeration, full bases unchanged under the budget, an 8-D state at the library's orders."""

import itertools
import math

import pytest
import torch

from cst_torchrl.basis import FEATURE_BUDGET, FourierBasis, fourier_plan, fourier_size, make_basis


def brute_force(dim, order, coupling):
    """Every vector of the full product with at most ``coupling`` nonzero entries, in the product's order."""
    return torch.tensor([c for c in itertools.product(range(order + 1), repeat=dim)
                         if sum(v > 0 for v in c) <= coupling], dtype=torch.float64)


@pytest.mark.parametrize("dim, order, coupling", [(5, 3, 2), (4, 4, 1), (6, 2, 3), (3, 5, 2), (1, 4, 1)])
def test_limited_coupling_is_the_brute_force_coefficient_set(dim, order, coupling):
    basis = FourierBasis(dim, order, coupling=coupling)
    expected = brute_force(dim, order, coupling)
    assert torch.equal(basis.coefficients, expected)
    assert basis.num_features == fourier_size(dim, order, coupling) == len(expected)
    x = torch.rand(7, dim, dtype=torch.float64)
    torch.testing.assert_close(basis(x), torch.cos(torch.pi * x @ expected.T))


@pytest.mark.parametrize("dim, order", [(4, 1), (4, 3), (4, 5), (2, 5), (3, 5), (1, 9), (5, 3), (6, 3)])
def test_full_bases_within_the_budget_are_unchanged(dim, order):
    """PinBall (4-D, orders 1, 3, 5), uBot (2-, 3-D, order 5) and up to 4,096 features: the full product."""
    basis = make_basis("fourier", dim, order)
    assert basis.coupling == dim and basis.order == order
    assert torch.equal(basis.coefficients,
                       torch.tensor(list(itertools.product(range(order + 1), repeat=dim)), dtype=torch.float64))
    assert basis.spec() == {"kind": "fourier", "dim": dim, "order": order}  # saved trees keep their format


def test_beyond_the_budget_pairwise_then_a_lower_order():
    assert fourier_plan(8, 3) == (3, 2) and FourierBasis(8, 3).num_features == 1 + 8 * 3 + 28 * 9
    assert fourier_plan(8, 5, budget=300) == (3, 2)  # order 5 pairwise has 741, order 4: 465, order 3: 277
    assert FourierBasis(8, 5, budget=300).spec() == {"kind": "fourier", "dim": 8, "order": 3, "coupling": 2}
    with pytest.raises(ValueError, match=r"coupling=3\): coupling must be in \[0, 8\] and its 1,789 features within"):
        FourierBasis(8, 3, coupling=3, budget=1000)
    # the rule is the only one: the smallest dimension whose full order-1 basis is over the budget is pairwise
    d = int(math.log2(FEATURE_BUDGET)) + 1
    assert FourierBasis(d, 1).coupling == 2


def test_an_8d_state_at_the_library_defaults_fits_in_megabytes():
    from cst_torchrl.agents.config import CSTConfig, FlatConfig
    from cst_torchrl.learners import LinearQ

    cfg = CSTConfig()
    for order in (cfg.options.order, cfg.manager.order, FlatConfig().order):
        basis = FourierBasis(8, order)
        assert basis.num_features <= FEATURE_BUDGET
        q = LinearQ.from_basis(basis, num_runs=10, num_actions=4, num_options=30)  # 10 runs, 30 options
        assert q.weight.numel() * q.weight.element_size() < 64 * 2**20
