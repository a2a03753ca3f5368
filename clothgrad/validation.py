"""Input checks shared by the torch-facing API: clear errors before any kernel runs."""

from __future__ import annotations

import torch


def check_tensor(
    name: str,
    value: object,
    shape: tuple[int, ...],
    *,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """Check that ``value`` is a finite tensor of the given shape, dtype and device.

    Raises:
        TypeError: Not a tensor, or the wrong dtype.
        ValueError: Wrong shape or device, or NaN/inf entries.
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype} (the simulator's), got {value.dtype}")
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}")
    if value.device != device:
        raise ValueError(f"{name} must be on device {device} (the simulator's), got {value.device}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return value


def check_index_range(name: str, index: torch.Tensor, count: int) -> None:
    """Check that every entry of an integer ``index`` tensor lies in ``[0, count)`` (one pass).

    Raises:
        ValueError: An entry out of range (the message gives the smallest and largest).
    """
    if index.numel():
        low, high = (int(v) for v in torch.aminmax(index))
        if low < 0 or high >= count:
            raise ValueError(f"{name} out of range [0, {count}): {low} … {high}")


DEGENERATE_AREA_RATIO = 1e-10
"""A face whose world-space area is at most this fraction of its rest (material-space) area is
degenerate: zero to round-off (float64 round-off of an area is ~1e-14 of it for the built-in
scenes; the crumpled 64 × 64 pyramid cloth's flattest triangle is at 3e-7)."""

COINCIDENT_DISTANCE_RATIO = 1e-9
"""Two distinct cloth vertices closer than this fraction of the mesh's rest edge length
(``sqrt`` of the mean rest face area) coincide (the closest pair of the built-in scenes' cloths
is 7e-3 of an edge apart)."""


def check_geometry(
    name: str,
    positions: torch.Tensor,
    faces: torch.Tensor,
    rest_area: torch.Tensor,
    *,
    coincident_vertices: bool,
) -> None:
    """Check that cloth vertex positions are not degenerate (before any step runs on them).

    Degenerate means: a face of zero world-space area (at most ``DEGENERATE_AREA_RATIO`` of its
    rest area; this includes a face with two coincident corners), in particular a collapsed
    state (every vertex at one point or on one line); and, with ``coincident_vertices``, two
    distinct vertices at the same position (closer than ``COINCIDENT_DISTANCE_RATIO`` rest edge
    lengths): a cloth–cloth contact at distance zero, whose normal is undefined.

    Args:
        name: What the positions are, for messages (``"state.x"``).
        positions: Vertex positions [m], [V, 3] (checked finite, any float dtype).
        faces: Vertex indices, int64 [F, 3].
        rest_area: Material-space face areas [m²], [F].
        coincident_vertices: Also reject coincident vertices (when collisions are simulated).

    Raises:
        ValueError: Naming the defect and the first offending faces or vertices.
    """
    x = positions.detach().to(torch.float64)
    corners = x[faces]
    twice_area = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).norm(dim=1)
    ratio = 0.5 * twice_area / rest_area.detach().to(torch.float64)
    flat = torch.nonzero(ratio <= DEGENERATE_AREA_RATIO).reshape(-1)
    edge = float(rest_area.detach().to(torch.float64).mean().sqrt())
    if flat.numel() == faces.shape[0]:
        spread = torch.linalg.svdvals(x - x.mean(dim=0)) / edge
        if float(spread[0]) <= COINCIDENT_DISTANCE_RATIO:
            shape = ": all vertices lie at one point"
        elif float(spread[1]) <= COINCIDENT_DISTANCE_RATIO:
            shape = ": all vertices lie on one line"
        else:
            shape = ""
        raise ValueError(
            f"{name} is collapsed{shape} (all {faces.shape[0]} faces have zero area); a cloth state needs "
            "non-degenerate triangles"
        )
    if flat.numel():
        shown = flat[:5].tolist()
        raise ValueError(
            f"{name} has {flat.numel()} degenerate faces (zero area: at most {DEGENERATE_AREA_RATIO:g} of the "
            f"rest area), first faces {shown} with area ratios {[float(f'{r:.3g}') for r in ratio[flat[:5]].tolist()]}"
        )
    if coincident_vertices and x.shape[0] > 1:
        from scipy.spatial import cKDTree

        pairs = cKDTree(x.cpu().numpy()).query_pairs(COINCIDENT_DISTANCE_RATIO * edge, output_type="ndarray")
        if pairs.shape[0]:
            raise ValueError(
                f"{name} has {pairs.shape[0]} pairs of coincident vertices (closer than "
                f"{COINCIDENT_DISTANCE_RATIO:g} rest edge lengths), first pairs {pairs[:5].tolist()}: a contact at "
                "distance zero has no normal; move them apart"
            )
