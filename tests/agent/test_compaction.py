"""GaussianSPA maths on small hand-checked cases, including N < 20."""

import math

import pytest
import torch

from cokoslam.agent.compaction import CompactionSchedule, GaussianSPA, keep_count, prox_keep_top, prox_keep_top_sorted, update_multiplier


def test_keep_count_small_n_removes_nothing():
    assert [keep_count(n, 0.95) for n in (0, 1, 5, 19)] == [0, 1, 5, 19]
    assert keep_count(20, 0.95) == 19
    assert keep_count(100, 0.95) == 95
    assert keep_count(10, 0.5) == 5
    assert keep_count(10, 1.0) == 10


def test_prox_keeps_k_largest_signed_values():
    v = torch.tensor([0.3, -0.5, 0.9, 0.1, 0.7])
    assert torch.equal(prox_keep_top(v, 3), torch.tensor([0.3, 0.0, 0.9, 0.0, 0.7]))
    assert torch.equal(prox_keep_top(v, 5), v)
    assert torch.equal(prox_keep_top(v, 0), torch.zeros(5))
    # -0.5 is the smallest signed value: with k=4 it is the one zeroed, not 0.1.
    assert torch.equal(prox_keep_top(v, 4), torch.tensor([0.3, 0.0, 0.9, 0.1, 0.7]))


def test_prox_ties_keep_exactly_k_by_index():
    v = torch.tensor([0.5, 0.2, 0.5, 0.5])
    z = prox_keep_top(v, 2)
    assert torch.equal(z, torch.tensor([0.5, 0.0, 0.5, 0.0]))
    assert int((z != 0).sum()) == 2


def test_prox_selection_equals_the_stable_sort_on_random_values_with_ties():
    g = torch.Generator().manual_seed(0)
    for trial in range(200):
        n = int(torch.randint(1, 300, (1,), generator=g))
        v = torch.randn(n, generator=g, dtype=torch.float64 if trial % 2 else torch.float32)
        if trial % 3 == 0:  # few distinct values: many ties at the threshold
            v = (v * 2).round() / 2
        for k in (0, 1, n // 3, n // 2, n - 1, n, n + 2):
            assert torch.equal(prox_keep_top(v, k), prox_keep_top_sorted(v, k)), (trial, n, k)


def test_multiplier_update():
    lam = torch.tensor([0.0, 0.1])
    a = torch.tensor([0.4, 0.2])
    z = torch.tensor([0.4, 0.0])
    assert torch.allclose(update_multiplier(lam, a, z), torch.tensor([0.0, 0.3]))


def test_one_admm_step_by_hand():
    spa = GaussianSPA(delta=0.5, kappa=0.5, epsilon=0.0)
    a = torch.tensor([0.9, 0.1, 0.6, 0.2])
    spa.begin(a)
    assert spa.k == 2 and torch.equal(spa.z, a) and torch.equal(spa.lam, torch.zeros(4))
    assert float(spa.penalty(a)) == pytest.approx(0.0)
    r = spa.step(a)
    # z = prox(a + 0) keeps 0.9 and 0.6; lam = a - z = [0, 0.1, 0, 0.2]; residual = 0.01 + 0.04.
    assert torch.allclose(spa.z, torch.tensor([0.9, 0.0, 0.6, 0.0]))
    assert torch.allclose(spa.lam, torch.tensor([0.0, 0.1, 0.0, 0.2]))
    assert r == pytest.approx(0.05)
    # penalty = delta/2 * ||a - z + lam||^2 = 0.25 * (0.2^2 + 0.4^2) = 0.05
    assert float(spa.penalty(a)) == pytest.approx(0.05)
    assert torch.equal(spa.zero_mask(), torch.tensor([False, True, False, True]))


def test_penalty_gradient_pushes_zeroed_opacities_down():
    spa = GaussianSPA(delta=1.0, kappa=0.5, epsilon=0.0)
    a = torch.tensor([0.9, 0.1, 0.6, 0.2], requires_grad=True)
    spa.begin(a)
    spa.step(a)
    spa.penalty(a).backward()
    # d/da = delta * (a - z + lam): positive for the zeroed entries, zero for the kept ones.
    assert torch.allclose(a.grad, torch.tensor([0.0, 0.2, 0.0, 0.4]))


def test_small_n_never_zeroes_everything():
    spa = GaussianSPA(delta=5e-4, kappa=0.95, epsilon=0.005)
    a = torch.rand(7)
    spa.begin(a)
    spa.step(a)
    assert not spa.zero_mask().any()
    assert spa.converged  # nothing to remove: a == z


def test_converges_and_stops_when_feasible():
    # Simulate an optimiser that follows the penalty gradient: the zeroed entries are driven to 0.
    torch.manual_seed(0)
    a = torch.rand(40) * 0.5 + 0.5
    a[:4] = 0.02
    spa = GaussianSPA(delta=1.0, kappa=0.9, epsilon=1e-4)
    spa.begin(a)
    for _ in range(200):
        if not spa.active:
            break
        a = a.detach().requires_grad_(True)
        spa.penalty(a).backward()
        a = (a - 0.5 * a.grad).clamp(0, 1)
        spa.step(a)
    assert spa.converged and spa.residual <= 1e-4
    assert int(spa.zero_mask().sum()) == 4 and spa.zero_mask()[:4].all()


def test_schedule_window():
    s = CompactionSchedule.for_iterations(1000, 0.7, 0.95)
    assert (s.start, s.end) == (700, 950)
    s = CompactionSchedule.for_iterations(10, 0.7, 0.95)
    assert s.start == 7 and s.end == 9
    s = CompactionSchedule.for_iterations(1, 0.7, 0.95)
    assert s.start == 0 and s.end == 1


def test_keep_rows_follows_external_pruning():
    spa = GaussianSPA(delta=1.0, kappa=0.5, epsilon=0.0)
    spa.begin(torch.tensor([0.9, 0.1, 0.6, 0.2]))
    spa.keep_rows(torch.tensor([True, False, True, True]))
    assert spa.z.shape == (3,) and spa.lam.shape == (3,) and spa.k == 2


def test_invalid_parameters():
    with pytest.raises(ValueError):
        GaussianSPA(delta=0.0, kappa=0.9, epsilon=0.1)
    with pytest.raises(ValueError):
        GaussianSPA(delta=1.0, kappa=1.5, epsilon=0.1)
    assert math.isinf(GaussianSPA(1.0, 0.5, 0.0).residual)
