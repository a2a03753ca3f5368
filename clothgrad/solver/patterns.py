"""The block pattern of the implicit matrix with contacts, kept from step to step.

Repulsion and friction between cloth vertices add 3 × 3 blocks outside the static pattern (faces,
hinges, diagonal). A step's contact blocks mostly fall where earlier steps' did, so the pattern is
kept and only grows: the same ``BlockPattern`` object (and with it the Cholesky analysis of
``solver.linear``) serves every step whose blocks it holds; blocks it lacks make a new, larger
pattern; when the pattern holds more than ``_GROWTH_LIMIT`` times the blocks a growing step
needs, it starts again from the static pattern plus that step's blocks (the fill-in of a
pattern of old contacts would cost every later factorization). Blocks a step does not use are
zeros of its matrix.

Measured on the crumpled 64 × 64 pyramid (100k proximity pairs, 1.8M pair blocks falling onto
92k distinct blocks): looking the blocks up in the kept pattern replaces sorting them each step.
"""

from __future__ import annotations

import numpy as np
import torch

from clothgrad.model import BlockPattern
from clothgrad.solver.blocks import Scatter

_GROWTH_LIMIT = 1.5


class GrowingPattern:
    """The static pattern grown by contact blocks (see the module docstring).

    Args:
        static: The static block pattern (faces, hinges, diagonal).
    """

    def __init__(self, static: BlockPattern):
        self.static = static
        self._static_keys = block_keys(static)
        self._use(self._static_keys)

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
            needed = np.union1d(self._static_keys, step_keys)
            self._use(grown if grown.size <= _GROWTH_LIMIT * needed.size else needed)
            position = np.searchsorted(self._keys, host)
        device = keys.device
        return self.pattern, self._static_index.to(device), torch.as_tensor(position, device=device)

    def row_scatter(self, device: torch.device) -> Scatter:
        """Sums over the block rows of the current pattern (for its mat-vecs), on ``device``."""
        if device not in self._row_scatters:
            self._row_scatters[device] = Scatter(self.pattern.rows.to(device), self.static.vertex_count)
        return self._row_scatters[device]

    def _use(self, keys: np.ndarray) -> None:
        vertex_count = self.static.vertex_count
        self._keys = keys
        self.pattern, _ = BlockPattern.from_pairs(keys // vertex_count, keys % vertex_count, vertex_count)
        self._static_index = torch.as_tensor(np.searchsorted(keys, self._static_keys))
        self._row_scatters: dict[torch.device, Scatter] = {}


def block_keys(pattern: BlockPattern) -> np.ndarray:
    """Sorted block keys ``row · V + col`` of a pattern, int64 [B]."""
    return pattern.rows.numpy() * pattern.vertex_count + pattern.cols.numpy()
