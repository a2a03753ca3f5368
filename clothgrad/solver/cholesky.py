"""CHOLMOD's supernodal sparse Cholesky (SuiteSparse, through ``cvxopt.cholmod``) on a fixed pattern.

A ``CholeskyPattern`` holds the lower triangle of a symmetric sparsity pattern as a CHOLMOD
matrix whose values are replaced in place (about 0.5 ms for 200k entries, against 6–9 ms for
building the matrix again). ``analyse`` runs the symbolic analysis (fill-reducing ordering,
supernodes), ``factorize`` the numeric factorization into the object it returned, which
``cholesky_solve`` then uses; a factor object can be factorized again with new values.
"""

from __future__ import annotations

import numpy as np


class CholeskyPattern:
    """The lower triangle of a symmetric ``size`` × ``size`` sparsity pattern.

    Args:
        rows, cols: Row and column of each entry, int [N], with ``rows >= cols``, no duplicates.
        size: Matrix dimension.

    Attributes:
        order: For each of CHOLMOD's stored entries (in its column-major order) the index of
            that entry in ``rows``/``cols``, int64 [N]: ``load`` takes ``values[order]``.
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, size: int):
        import cvxopt

        if np.any(rows < cols):
            raise ValueError("CholeskyPattern takes the lower triangle only (rows >= cols)")
        # cvxopt sorts the entries into its own order: read that order back from values that
        # are the entries' indices
        self.matrix = cvxopt.spmatrix(
            cvxopt.matrix(np.arange(rows.size, dtype=np.float64)),
            cvxopt.matrix(np.asarray(rows, dtype=np.int64)),
            cvxopt.matrix(np.asarray(cols, dtype=np.int64)),
            (size, size),
        )
        self.order = np.array(self.matrix.V, dtype=np.float64).reshape(-1).astype(np.int64)
        if self.order.size != rows.size:
            raise ValueError("CholeskyPattern entries must be unique")
        self.size = size

    def load(self, ordered_values: np.ndarray) -> None:
        """Replace the matrix values (float64 [N], in ``order``)."""
        import cvxopt

        self.matrix.V = cvxopt.matrix(np.ascontiguousarray(ordered_values, dtype=np.float64))

    def analyse(self):
        """A new factor object: the symbolic analysis of the pattern."""
        from cvxopt import cholmod

        return cholmod.symbolic(self.matrix, uplo="L")

    def factorize(self, factor) -> None:
        """Numeric factorization of the loaded values into ``factor`` (from ``analyse``).

        Raises:
            ArithmeticError: The matrix is not positive definite.
        """
        from cvxopt import cholmod

        cholmod.numeric(self.matrix, factor)


def cholesky_solve(factor, rhs: np.ndarray) -> np.ndarray:
    """``A⁻¹ rhs`` for a factorized ``A`` and a float64 vector ``rhs`` [size]."""
    import cvxopt
    from cvxopt import cholmod

    solution = cvxopt.matrix(np.ascontiguousarray(rhs, dtype=np.float64))
    cholmod.solve(factor, solution)
    return np.array(solution, dtype=np.float64).reshape(-1)
