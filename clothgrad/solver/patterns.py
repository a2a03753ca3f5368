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
Only the distinct blocks above the diagonal are looked up (the pattern is symmetric, and the
diagonal blocks are static): ~47k keys instead of 1.8M, found from one sort of the pairs' ~700k
upper keys (``unique_inverse``); the rest are read off per-pattern tables of each block's mirror
and each vertex's diagonal block. On the pyramid's steps 2–3 (105k–123k pairs) that takes
the lookup from 0.43–0.51 s to ~0.05 s a step, with the same blocks.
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
        self._known: dict[bytes, _KnownPattern] = {}

    def get(self, keys: np.ndarray) -> "_KnownPattern":
        """The pattern of the sorted block keys ``keys`` (``row · V + col``, int64 [B], a
        symmetric superset of the static ones) with its lookup tables."""
        name = keys.tobytes()
        known = self._known.pop(name, None)
        if known is None:
            known = _KnownPattern(keys, self.static, self.static_keys)
        self._known[name] = known  # most recently used last
        while len(self._known) > _PATTERNS_KEPT:
            self._known.pop(next(iter(self._known)))
        return known


class _KnownPattern:
    """A pattern of a ``PatternCache`` and its lookup tables.

    Attributes:
        pattern: The block pattern of the sorted keys.
        static_index: The index in it of every static block, int64 [B_static].
        mirror: The index of the mirror (col, row) of every block, and B for B, int64 [B + 1].
        diagonal: The index of every vertex's diagonal block, int64 [V].
    """

    def __init__(self, keys: np.ndarray, static: BlockPattern, static_keys: np.ndarray):
        vertex_count = static.vertex_count
        self.pattern, _ = BlockPattern.from_pairs(keys // vertex_count, keys % vertex_count, vertex_count)
        self.static_index = torch.as_tensor(np.searchsorted(keys, static_keys))
        mirror = np.searchsorted(keys, _mirrored(keys, vertex_count))
        self.mirror = np.append(mirror, keys.size)
        self.diagonal = np.searchsorted(keys, np.arange(vertex_count) * (vertex_count + 1))


class GrowingPattern:
    """The static pattern grown by contact blocks (see the module docstring).

    Args:
        cache: The patterns met before (on the static pattern it grows from), shared by the
            rollouts of a simulator.
    """

    def __init__(self, cache: PatternCache):
        self._cache = cache
        self._use(cache.static_keys)

    def locate(self, vertices: torch.Tensor, free: torch.Tensor) -> tuple[BlockPattern, torch.Tensor, torch.Tensor]:
        """The pattern for a step whose contacts couple the vertices of each contact.

        Args:
            vertices: The vertices of each contact, int64 [P, k] (distinct within a contact).
            free: Which of them have blocks (cloth vertices), bool [P, k].

        Returns:
            The pattern (B blocks), the index in it of every static block [B_static], and the
            block of every vertex pair of every contact, int64 [P, k, k]: that of
            ``(vertices[p, a], vertices[p, b])`` where both are free, else B.
        """
        count, k = vertices.shape
        vertex_count = self._cache.static.vertex_count
        host, host_free = vertices.cpu().numpy(), free.cpu().numpy()
        first, second = np.triu_indices(k, 1)
        a, b = host[:, first], host[:, second]
        coupled = host_free[:, first] & host_free[:, second]
        ascending = a < b
        upper = np.minimum(a, b) * vertex_count + np.maximum(a, b)
        step_upper, inverse = unique_inverse(upper[coupled])
        position = np.minimum(np.searchsorted(self._keys, step_upper), self._keys.size - 1)
        if np.any(self._keys[position] != step_upper):
            step_keys = _union(step_upper, _mirrored(step_upper, vertex_count))
            grown = _union(self._keys, step_keys)
            needed = _union(self._cache.static_keys, step_keys)
            self._use(grown if grown.size <= _GROWTH_LIMIT * needed.size else needed)
            position = np.searchsorted(self._keys, step_upper)
        known = self._known
        none = known.pattern.block_count
        upper_slot = np.full(coupled.shape, none, dtype=np.int64)
        upper_slot[coupled] = position[inverse]
        lower_slot = known.mirror[upper_slot]
        slots = np.empty((count, k, k), dtype=np.int64)
        slots[:, first, second] = np.where(ascending, upper_slot, lower_slot)
        slots[:, second, first] = np.where(ascending, lower_slot, upper_slot)
        slots[:, np.arange(k), np.arange(k)] = np.where(host_free, known.diagonal[np.where(host_free, host, 0)], none)
        device = vertices.device
        return known.pattern, known.static_index.to(device), torch.as_tensor(slots, device=device)

    def _use(self, keys: np.ndarray) -> None:
        self._keys = keys
        self._known = self._cache.get(keys)

    @property
    def pattern(self) -> BlockPattern:
        """The pattern of the last ``locate`` (the static one before any)."""
        return self._known.pattern


def _mirrored(keys: np.ndarray, vertex_count: int) -> np.ndarray:
    """The keys ``col · V + row`` of the blocks with keys ``row · V + col``, int64 [N]."""
    return (keys % vertex_count) * vertex_count + keys // vertex_count


def _union(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The sorted distinct keys of two int64 arrays (``np.union1d`` by a plain sort: its
    hash-based ``unique`` took 18 ms for 200k keys, the sort 3 ms)."""
    keys = np.concatenate([first, second])
    keys.sort()
    distinct = np.ones(keys.size, dtype=bool)
    distinct[1:] = keys[1:] != keys[:-1]
    return keys[distinct]


def unique_inverse(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True)`` for nonnegative int64 keys [N], by one plain sort
    of keys and positions packed into int64 where both fit (1.7 times faster on 1.3M keys)."""
    position_bits = max(int(keys.size - 1).bit_length(), 1)
    if keys.size == 0 or int(keys.max()).bit_length() + position_bits > 62:
        unique, inverse = np.unique(keys, return_inverse=True)
        return unique, inverse.reshape(-1)
    packed = np.sort((keys << position_bits) | np.arange(keys.size))
    sorted_keys, order = packed >> position_bits, packed & ((1 << position_bits) - 1)
    first = np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]])
    inverse = np.empty(keys.size, dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    return sorted_keys[first], inverse


def block_keys(pattern: BlockPattern) -> np.ndarray:
    """Sorted block keys ``row · V + col`` of a pattern, int64 [B]."""
    return pattern.rows.numpy() * pattern.vertex_count + pattern.cols.numpy()
