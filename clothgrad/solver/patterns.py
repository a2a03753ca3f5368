"""The block pattern of the implicit matrix with contacts, kept from step to step.

Repulsion and friction between cloth vertices add 3 × 3 blocks outside the static pattern (faces,
hinges, diagonal). A step's contact blocks mostly fall where earlier steps' did, so the pattern is
kept and only grows: the same ``BlockPattern`` object (and with it the Cholesky analysis of
``solver.linear``) serves every step whose blocks it holds; blocks it lacks make a new, larger
pattern; when the pattern holds more than ``_GROWTH_LIMIT`` times the blocks a growing step
needs, it starts again from the static pattern plus that step's blocks (the fill-in of a
pattern of old contacts would cost every later factorization). Blocks a step does not use are
zeros of its matrix. Every rollout starts again from the static pattern; the patterns it meets
that an earlier rollout met come from the simulator's ``PatternCache`` (same object, same
analysis, same bits).

Measured on the crumpled 64 × 64 pyramid (100k proximity pairs, 1.8M pair blocks falling onto
92k distinct blocks): looking the blocks up in the kept pattern replaces sorting them each step.
"""

from __future__ import annotations

import numpy as np
import torch

from clothgrad.model import BlockPattern

_GROWTH_LIMIT = 1.5
_PATTERNS_KEPT = 8
"""Patterns a ``PatternCache`` keeps (most recently used): a wind rollout of 50 steps meets ~5."""


class PatternCache:
    """The patterns met so far (the static pattern plus contact blocks), by their block keys.

    A ``GrowingPattern`` starts again from the static pattern on every rollout, so that a
    rollout's bits do not depend on earlier ones; a rollout that meets the block set of an
    earlier one gets the same ``BlockPattern`` object from here, and with it the Cholesky
    analysis and the idle factors that ``solver.linear`` keeps per pattern object (a new object
    is analysed again: ~0.8 ms a step on the 289-vertex wind mesh, as much as its numeric
    factorization).

    Args:
        static: The static block pattern (faces, hinges, diagonal).
    """

    def __init__(self, static: BlockPattern):
        self.static = static
        self.static_keys = block_keys(static)
        self._known: dict[bytes, tuple[BlockPattern, torch.Tensor]] = {}

    def get(self, keys: np.ndarray) -> tuple[BlockPattern, torch.Tensor]:
        """The pattern of the sorted block keys ``keys`` (``row · V + col``, int64 [B], a
        superset of the static ones) and the index in it of every static block [B_static]."""
        name = keys.tobytes()
        known = self._known.pop(name, None)
        if known is None:
            vertex_count = self.static.vertex_count
            pattern, _ = BlockPattern.from_pairs(keys // vertex_count, keys % vertex_count, vertex_count)
            known = pattern, torch.as_tensor(np.searchsorted(keys, self.static_keys))
        self._known[name] = known  # most recently used last
        while len(self._known) > _PATTERNS_KEPT:
            self._known.pop(next(iter(self._known)))
        return known


class GrowingPattern:
    """The static pattern grown by contact blocks (see the module docstring).

    Args:
        cache: The patterns met before (on the static pattern it grows from), shared by the
            rollouts of a simulator.
    """

    def __init__(self, cache: PatternCache):
        self._cache = cache
        self._use(cache.static_keys)

    def locate(self, keys: torch.Tensor) -> tuple[BlockPattern, torch.Tensor, torch.Tensor]:
        """The pattern for a step whose contacts add the blocks ``keys`` (``row · V + col``, int64 [N],
        repeats allowed).

        Returns:
            The pattern, the index in it of every static block [B] and of every key [N].
        """
        host = keys.cpu().numpy()
        position = np.minimum(np.searchsorted(self._keys, host), self._keys.size - 1)
        missing = self._keys[position] != host
        if np.any(missing):
            step_keys = np.unique(host)
            grown = np.union1d(self._keys, step_keys)
            needed = np.union1d(self._cache.static_keys, step_keys)
            self._use(grown if grown.size <= _GROWTH_LIMIT * needed.size else needed)
            position = np.searchsorted(self._keys, host)
        device = keys.device
        return self.pattern, self._static_index.to(device), torch.as_tensor(position, device=device)

    def _use(self, keys: np.ndarray) -> None:
        self._keys = keys
        self.pattern, self._static_index = self._cache.get(keys)


def block_keys(pattern: BlockPattern) -> np.ndarray:
    """Sorted block keys ``row · V + col`` of a pattern, int64 [B]."""
    return pattern.rows.numpy() * pattern.vertex_count + pattern.cols.numpy()
