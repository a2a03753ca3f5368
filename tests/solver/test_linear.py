"""The sparse solve and its adjoint (Cholesky and SuperLU paths); the scatter-sum used for assembly."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

from clothgrad.model import BlockPattern
from clothgrad.solver.blocks import Scatter, block_matvec, block_sums
from clothgrad.solver.linear import LinearSolver, block_solve
from clothgrad.solver import linear, patterns
from clothgrad.solver.patterns import GrowingPattern, PatternCache

F64 = torch.float64


def mirror_index(pattern: BlockPattern) -> torch.Tensor:
    """Index of the block (c, r) for each block (r, c) of a structurally symmetric pattern."""
    keys = pattern.rows * pattern.vertex_count + pattern.cols
    return torch.searchsorted(keys, pattern.cols * pattern.vertex_count + pattern.rows)


def symmetric(blocks: torch.Tensor, pattern: BlockPattern) -> torch.Tensor:
    """``(A + Aᵀ) / 2`` on the pattern (differentiable)."""
    return 0.5 * (blocks + blocks[mirror_index(pattern)].transpose(1, 2))


def random_spd_blocks(pattern: BlockPattern, seed: int = 0, *, shift: float = 20.0) -> torch.Tensor:
    """Symmetric blocks on ``pattern``, diagonally dominant (positive definite) for a large ``shift``."""
    g = torch.Generator().manual_seed(seed)
    blocks = symmetric(torch.randn(pattern.block_count, 3, 3, generator=g, dtype=F64), pattern)
    diagonal = pattern.rows == pattern.cols
    blocks[diagonal] += shift * torch.eye(3, dtype=F64)
    return blocks


def chain_pattern(vertex_count: int, *, extra: list[tuple[int, int]] = ()) -> BlockPattern:
    """Blocks (i, i), (i, i ± 1), and each ``extra`` pair in both orders."""
    rows = [np.arange(vertex_count), np.arange(vertex_count - 1), np.arange(1, vertex_count)]
    cols = [np.arange(vertex_count), np.arange(1, vertex_count), np.arange(vertex_count - 1)]
    for a, b in extra:
        rows.append(np.array([a, b]))
        cols.append(np.array([b, a]))
    return BlockPattern.from_pairs(np.concatenate(rows), np.concatenate(cols), vertex_count)[0]


def dense(blocks: torch.Tensor, pattern: BlockPattern) -> torch.Tensor:
    n = pattern.vertex_count
    out = torch.zeros(n, 3, n, 3, dtype=F64)
    out[pattern.rows, :, pattern.cols, :] = blocks
    return out.reshape(3 * n, 3 * n)


@pytest.mark.parametrize("method", ["auto", "lu"])
def test_block_solve_matches_a_dense_solve(method):
    """The Cholesky (auto) and SuperLU solves on the block pattern equal a dense solve."""
    pattern = chain_pattern(6)
    blocks = random_spd_blocks(pattern)
    rhs = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    solver = LinearSolver(method=method)
    z = block_solve(blocks, rhs, pattern, solver)
    assert solver.last_report.method == ("cholesky" if method == "auto" else "lu")
    expected = torch.linalg.solve(dense(blocks, pattern), rhs.reshape(-1)).reshape(6, 3)
    torch.testing.assert_close(z, expected, rtol=1e-12, atol=1e-14)


def test_cholesky_solve_and_adjoint_gradcheck():
    """The Cholesky path's solution and adjoint (∂L/∂b = A⁻ᵀ ḡ, ∂L/∂A_ij = −d_i z_jᵀ) match finite
    differences along symmetric perturbations (every evaluation stays on the Cholesky path)."""
    pattern = chain_pattern(4, extra=[(0, 3)])
    solver = LinearSolver()
    blocks = random_spd_blocks(pattern).requires_grad_(True)
    rhs = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=F64).requires_grad_(True)
    methods = set()

    def solve(a, b):
        z = block_solve(symmetric(a, pattern), b, pattern, solver)
        methods.add(solver.last_report.method)
        return z

    assert torch.autograd.gradcheck(solve, (blocks, rhs), eps=1e-6, atol=1e-8)
    assert methods == {"cholesky"}


def test_lu_adjoint_gradcheck():
    """The SuperLU path's adjoint matches finite differences in every (also non-symmetric) block entry."""
    pattern = chain_pattern(4)
    blocks = random_spd_blocks(pattern).requires_grad_(True)
    rhs = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=F64).requires_grad_(True)
    solver = LinearSolver(method="lu")
    assert torch.autograd.gradcheck(lambda a, b: block_solve(a, b, pattern, solver), (blocks, rhs), eps=1e-6, atol=1e-8)


def test_cholesky_and_lu_give_the_same_solution_and_gradient():
    """On a symmetric positive definite matrix the Cholesky path and SuperLU agree in value and gradient."""
    pattern = chain_pattern(7, extra=[(1, 5), (2, 6)])
    rhs = torch.randn(7, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    results = {}
    for method in ("auto", "lu"):
        blocks = random_spd_blocks(pattern, shift=8.0).requires_grad_(True)
        b = rhs.clone().requires_grad_(True)
        solver = LinearSolver(method=method)
        z = block_solve(blocks, b, pattern, solver)
        (z * torch.linspace(-1, 1, 21, dtype=F64).reshape(7, 3)).sum().backward()
        results[solver.last_report.method] = (z.detach(), blocks.grad, b.grad)
    for cholesky, lu in zip(results["cholesky"], results["lu"]):
        torch.testing.assert_close(cholesky, lu, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("case", ["indefinite", "non-symmetric"])
def test_fallback_to_lu_is_reported_and_exact(case):
    """A matrix that is not symmetric positive definite goes to SuperLU, the report says why, and
    the solution and its gradient are exact (dense solve, finite differences)."""
    pattern = chain_pattern(5)
    blocks = random_spd_blocks(pattern, shift=0.5 if case == "indefinite" else 20.0)
    if case == "non-symmetric":
        blocks[1, 0, 2] += 0.3
    rhs = torch.randn(5, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    if case == "indefinite":
        assert torch.linalg.eigvalsh(dense(blocks, pattern)).min() < 0
    solver = LinearSolver()
    z = block_solve(blocks, rhs, pattern, solver)
    report = solver.last_report
    assert report.method == "lu"
    assert report.reason == ("not positive definite" if case == "indefinite" else "not symmetric")
    expected = torch.linalg.solve(dense(blocks, pattern), rhs.reshape(-1)).reshape(5, 3)
    torch.testing.assert_close(z, expected, rtol=1e-10, atol=1e-12)
    a, b = blocks.clone().requires_grad_(True), rhs.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: block_solve(a, b, pattern, solver), (a, b), eps=1e-6, atol=1e-8)


def test_symbolic_analysis_is_reused_per_pattern():
    """One symbolic analysis per pattern: solves on the same pattern reuse it."""
    solver = LinearSolver()
    rhs = torch.ones(8, 3, dtype=F64)
    first, second = chain_pattern(8, extra=[(0, 4), (2, 7)]), chain_pattern(8, extra=[(1, 6)])
    analysed = []
    for pattern in (first, first, second, first, second):
        blocks = random_spd_blocks(pattern)
        z = block_solve(blocks, rhs, pattern, solver)
        expected = torch.linalg.solve(dense(blocks, pattern), rhs.reshape(-1)).reshape(8, 3)
        torch.testing.assert_close(z, expected, rtol=1e-12, atol=1e-14)
        assert solver.last_report.method == "cholesky"
        analysed.append(solver.last_report.analysed)
    assert analysed == [True, False, True, False, False]


def contacts(*groups: tuple[int, ...], vertex_count: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    """``GrowingPattern.locate``'s arguments for contacts of the given vertices (those
    ``>= vertex_count`` are not free: obstacle vertices)."""
    vertices = torch.tensor(groups, dtype=torch.int64)
    return vertices, vertices < vertex_count


def test_contact_pattern_grows_only_for_new_blocks():
    """The pattern with contacts is kept while a step's blocks fall inside it (same object, so
    the same analysis), grows for new blocks, and starts again from the static pattern when it
    would hold more than 1.5 times the blocks a step needs."""
    static = chain_pattern(12)
    patterns = GrowingPattern(PatternCache(static))
    n = 12
    pattern, static_index, slots = patterns.locate(*contacts((0, 5)))
    keys = pattern.rows * n + pattern.cols
    assert keys[slots].tolist() == [[[0, 5], [5 * n, 5 * n + 5]]]
    assert keys[static_index].tolist() == (static.rows * n + static.cols).tolist()
    assert patterns.locate(*contacts((5, 0)))[0] is pattern
    grown = patterns.locate(*contacts((1, 7)))[0]
    assert grown is not pattern and grown.block_count == static.block_count + 4
    # 15 contacts (two of them known), then 5 others: keeping all would make 74 blocks for the
    # 44 that step needs, so the pattern starts again from the static one
    far = [(a, b) for a in range(n) for b in range(a + 2, n)]
    assert patterns.locate(*contacts(*far[:15]))[0].block_count == static.block_count + 30
    restarted = patterns.locate(*contacts(*far[15:20]))[0]
    assert restarted.block_count == static.block_count + 10


def test_contact_blocks_are_those_of_a_full_lookup():
    """Every (a, b) of every four-vertex contact gets the block of key ``a · V + b`` in the
    pattern (above and below the diagonal, on it), and B where a vertex is not free."""
    n = 12
    rng = np.random.default_rng(3)
    groups = [tuple(int(v) for v in rng.choice(n + 3, 4, replace=False)) for _ in range(40)]
    vertices, free = contacts(*groups)
    pattern, _, slots = GrowingPattern(PatternCache(chain_pattern(n))).locate(vertices, free)
    keys = (pattern.rows * n + pattern.cols).numpy()
    pair_keys = (vertices[:, :, None] * n + vertices[:, None, :]).numpy()
    both = (free[:, :, None] & free[:, None, :]).numpy()
    expected = np.where(both, np.searchsorted(keys, pair_keys), pattern.block_count)
    assert both.any() and not both.all()
    np.testing.assert_array_equal(slots.numpy(), expected)
    np.testing.assert_array_equal(keys[slots.numpy()[both]], pair_keys[both])


@pytest.mark.parametrize("high", [50, 2**40, 2**61])
def test_unique_inverse_matches_numpy(high):
    """The packed-sort unique of block keys equals ``np.unique`` with ``return_inverse``
    (repeated keys; keys too wide to pack take numpy's path)."""
    keys = np.random.default_rng(high % 97).integers(0, high, 5000)
    unique, inverse = patterns.unique_inverse(keys)
    expected_unique, expected_inverse = np.unique(keys, return_inverse=True)
    np.testing.assert_array_equal(unique, expected_unique)
    np.testing.assert_array_equal(inverse, expected_inverse)


def test_growing_patterns_sharing_a_cache_meet_the_same_pattern_objects():
    """Two GrowingPatterns on one PatternCache (two rollouts of a simulator) get the same
    pattern object for the same blocks, each starting from the static pattern; on another
    cache, or once the cache has dropped it (least recently used), a new object."""
    static = chain_pattern(12)
    n = 12
    cache = PatternCache(static)
    first, second = GrowingPattern(cache), GrowingPattern(cache)
    pair = contacts((0, 5))
    grown = first.locate(*pair)[0]
    assert second.locate(*pair)[0] is grown
    assert GrowingPattern(PatternCache(static)).locate(*pair)[0] is not grown
    for k in range(patterns._PATTERNS_KEPT):
        GrowingPattern(cache).locate(*contacts((k + 2, (k + 6) % n)))
    assert GrowingPattern(cache).locate(*pair)[0] is not grown


def test_idle_factors_share_one_budget_over_the_analyses(monkeypatch):
    """The idle factors of all analyses of a solver stay within one memory budget (at least
    one per analysis), and an analysis the solver drops gives its budget back."""
    pattern_a, pattern_b = chain_pattern(6), chain_pattern(6, extra=[(0, 3)])
    probe = LinearSolver()
    block_solve(random_spd_blocks(pattern_a), torch.ones(6, 3, dtype=F64), pattern_a, probe)
    factor_bytes = next(iter(probe._analyses.values()))._factor_bytes
    monkeypatch.setattr(linear, "_POOL_BYTES", 3 * factor_bytes)
    solver = LinearSolver()
    rhs = torch.ones(6, 3, dtype=F64)
    for pattern in (pattern_a, pattern_b):
        blocks = random_spd_blocks(pattern).requires_grad_(True)
        zs = [block_solve(blocks, rhs, pattern, solver) for _ in range(3)]
        torch.stack(zs).sum().backward()
        del zs
        gc.collect()
    analyses = list(solver._analyses.values())
    assert [len(a._free) for a in analyses] == [3, 1]
    assert solver._idle.left == -analyses[1]._factor_bytes
    monkeypatch.setattr(linear, "_ANALYSES_KEPT", 1)
    pattern_c = chain_pattern(6, extra=[(1, 4)])
    block_solve(random_spd_blocks(pattern_c), rhs, pattern_c, solver)
    gc.collect()
    (kept,) = solver._analyses.values()
    assert all(not a._free for a in analyses)
    assert solver._idle.left == 3 * factor_bytes - kept._factor_bytes * len(kept._free)


def test_factorizations_are_released_after_backward():
    """A factorization lives exactly as long as the graph that needs it for the adjoint solve:
    its CHOLMOD factor returns to the pool, and further solves need no new analysis."""
    pattern = chain_pattern(6)
    solver = LinearSolver()
    blocks = random_spd_blocks(pattern).requires_grad_(True)
    rhs = torch.ones(6, 3, dtype=F64)
    zs = [block_solve(blocks * (1 + 0.1 * k), rhs, pattern, solver) for k in range(3)]
    torch.stack(zs).sum().backward()
    del zs
    gc.collect()
    for _ in range(3):
        with torch.no_grad():
            block_solve(blocks, rhs, pattern, solver)
        assert not solver.last_report.analysed


def test_scatter_sums_rows_and_its_adjoint_gathers():
    """Scatter equals index_add, and its gradient passes gradcheck."""
    index = torch.tensor([2, 0, 2, 1, 2, 0])
    values = torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(3), dtype=F64, requires_grad=True)
    scatter = Scatter(index, 4)
    expected = torch.zeros(4, 3, 3, dtype=F64).index_add(0, index, values)
    torch.testing.assert_close(scatter(values), expected, rtol=0, atol=1e-15)
    assert not scatter(values)[3].any()
    assert torch.autograd.gradcheck(scatter, (values,))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_block_sums_add_in_order_with_one_rounding(dtype):
    """``block_sums`` is ``factor ×`` the blocks summed by target, each entry updated in block
    order by a fused multiply–add (t ← fl(t + factor · b), one rounding), exactly: against a
    reference in exact rational arithmetic, rounded after every block; and within rounding of
    torch's ``index_add`` (on AVX2 CPUs the same bits)."""
    from fractions import Fraction

    generator = torch.Generator().manual_seed(7)
    index = torch.randint(0, 5, (40,), generator=generator)
    blocks = (torch.randn(40, 3, 3, generator=generator, dtype=F64) * 1e3).to(dtype)
    factor = -(0.02 * 0.02)
    total = block_sums(blocks, index, 6, factor)
    expected = torch.zeros(6, 3, 3, dtype=dtype)
    factor_exact = Fraction(float(torch.tensor(factor, dtype=dtype)))
    for k in range(40):
        for r in range(3):
            for c in range(3):
                exact = Fraction(expected[index[k], r, c].item()) + factor_exact * Fraction(blocks[k, r, c].item())
                expected[index[k], r, c] = float(exact)  # to float64, then (float32) to the dtype
    assert torch.equal(total, expected)
    assert not total[5].any()
    reference = torch.zeros(6, 3, 3, dtype=dtype).index_add(0, index, blocks, alpha=factor)
    torch.testing.assert_close(total, reference, rtol=4 * torch.finfo(dtype).eps, atol=0)


def test_block_sums_gradient_and_checks():
    """The gradient of ``block_sums`` passes gradcheck; an index of another dtype or length, or out
    of range, is refused before the kernel runs."""
    index = torch.tensor([2, 0, 2, 1, 2, 0])
    values = torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(3), dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: block_sums(v, index, 4, -0.3), (values,))
    with pytest.raises(ValueError, match="int64 index"):
        block_sums(values, index.to(torch.int32), 4, 1.0)
    with pytest.raises(ValueError, match="int64 index"):
        block_sums(values, index[:-1], 4, 1.0)
    with pytest.raises(ValueError, match="out of range"):
        block_sums(values, index, 2, 1.0)


def test_block_matvec_matches_dense_product():
    """The block-sparse mat-vec equals the dense product."""
    pattern = chain_pattern(5)
    blocks = random_spd_blocks(pattern)
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    y = block_matvec(blocks, pattern.cols, Scatter(pattern.rows, 5), x)
    torch.testing.assert_close(y.reshape(-1), dense(blocks, pattern) @ x.reshape(-1), rtol=1e-13, atol=1e-13)
