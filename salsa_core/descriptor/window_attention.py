"""Window self-attention over sparse points with contextual relative position encoding.

Points are grouped into windows: the window index of a point is ``floor((p - origin) / size)``
per axis, with ``origin`` the per-cloud minimum of the coordinates, so windows never cross
clouds and a cloud's windows do not depend on the other clouds of its batch (upstream uses the
batch-wide minimum, the same for a batch of one). Inside a window every point attends to every
other one. The coordinates are either Cartesian (cubic windows) or spherical (radial windows:
azimuth deg, polar angle deg, range m).

Relative position encoding (the "contextual" encoding of SphereFormer): the position of a point
inside its window is quantised into ``grid_length`` cells per axis; for a query i and key j the
cell difference per axis picks a row of three learned tables (L, 3, heads, head_dim) that are
added to the query, key and value terms:

    logit_ij = q_i . k_j + sum_a q_i . Tq[r_ija, a] + sum_a k_j . Tk[r_ija, a]
    out_i    = sum_j softmax_j(logit_ij) (v_j + sum_a Tv[r_ija, a])

with ``r_ija = cell_ia - cell_ja + grid_length - 1``. On radial windows the range axis uses an
exponential split of the range difference instead (fine bins near 0, doubling every two bins).

Windows are sorted, split into chunks of at most ``max_points`` points (windows larger than that
attend within their chunks only; none is that large on KITTI scans with the default 256), and
chunks are padded into a few buckets of fixed size so that attention runs as batched matrix
products without Python loops over windows. Buckets hold at most ``BUCKET_MAX_PAIRS`` padded
query-key pairs, which bounds the memory of very large clouds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

_WINDOW_BITS = 16  # bits per axis of a window key
_BUCKET_SIZES = (2, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)
_BUCKET_OVERHEAD = 16384  # cost of one more bucket, in padded query-key pairs (measured on the CPU)
BUCKET_MAX_PAIRS = 1 << 21  # padded query-key pairs per bucket at most; larger ones are split (bounds memory)


@dataclass(frozen=True)
class WindowBucket:
    """Chunks of windows padded to one size K.

    Attributes:
        index: (B, K) int64 point of each slot (padding slots repeat a valid point).
        key_bias: (B, 1, K) float32 added to the attention logits: 0, or -inf on padding slots.
        valid: (V,) int64 flat position (in B * K) of the valid slots.
        range_rows: (B, K, K) uint8 RPE table row of the range axis for query slot i and key
            slot j (radial windows only; None for cubic windows).
    """

    index: torch.Tensor
    key_bias: torch.Tensor
    valid: torch.Tensor
    range_rows: torch.Tensor | None


@dataclass(frozen=True)
class WindowPartition:
    """Points of one level grouped into attention windows.

    The A "cell axes" are those whose table row is a cell difference (all 3 for cubic windows,
    azimuth and polar angle for radial ones).

    Attributes:
        buckets: the padded chunks, one entry per distinct chunk size.
        cells: (N, A) int64 cell ``c`` of each point inside its window per cell axis, in [0, G).
        restore: (N,) int64; ``concat(valid slots of every bucket)[restore]`` is in point order.
        grid_length: G, cells per window axis.
        table_length: L, rows of the RPE tables (2G - 1 cubic, 2G radial).
    """

    buckets: tuple[WindowBucket, ...]
    cells: torch.Tensor
    restore: torch.Tensor
    grid_length: int
    table_length: int

    @property
    def cell_axes(self) -> int:
        return int(self.cells.shape[1])

    @property
    def has_range_axis(self) -> bool:
        return self.cell_axes < 3


def cartesian_to_spherical(xyz: torch.Tensor) -> torch.Tensor:
    """(N, 3) x, y, z (m) -> (N, 3) azimuth in [0, 360) deg, polar angle in [0, 180] deg, range (m).

    Azimuth is ``atan2(y, x) + 180 deg``; the polar angle is measured from +z.
    """
    x, y, z = xyz.unbind(dim=1)
    azimuth = torch.rad2deg(torch.atan2(y, x) + math.pi)
    polar = torch.rad2deg(torch.atan2(torch.sqrt(x * x + y * y), z))
    return torch.stack([azimuth, polar, xyz.norm(dim=1)], dim=1)


def exponential_split(difference: torch.Tensor, unit: float) -> torch.Tensor:
    """Signed bin of a range difference (m) with bins that widen with distance.

    Bins for d >= 0: [0, a) -> 0, [a, 2a) -> 1, [2a, 4a) -> 2, [4a, 6a) -> 3, [6a, 10a) -> 4, ...
    (the bin width doubles every two bins); negative differences mirror to -1, -2, ...

    Args:
        difference: (...) float range differences in metres.
        unit: a, the width of the first bins in metres.

    Returns:
        (...) int64 signed bin.
    """
    magnitude = difference.abs()
    level = 2 * torch.floor(torch.log2((magnitude + 2 * unit) / unit)) - 2
    level += (3 * torch.exp2(torch.floor(level / 2)) - 2) * unit <= magnitude
    return torch.where(difference >= 0, level, -level - 1).long()


def _cloud_minimum(positions: torch.Tensor, batch: torch.Tensor, num_clouds: int) -> torch.Tensor:
    """(num_clouds, 3) per-cloud minimum of (N, 3) positions."""
    minimum = positions.new_full((num_clouds, 3), float("inf"))
    return minimum.scatter_reduce_(0, batch.unsqueeze(1).expand(-1, 3), positions, reduce="amin")


def _bucket_size(chunk_size: torch.Tensor, max_points: int) -> torch.Tensor:
    """Padded size of each chunk, choosing the bucket sizes that minimise the attention cost.

    Candidate sizes grow by about sqrt 2 up to ``max_points``. Each chunk goes to the smallest
    chosen size that holds it; the cost of a bucket is ``_BUCKET_OVERHEAD`` plus its padded
    query-key pairs (chunks x size^2). A dynamic programme over the sorted candidates picks the
    cheapest set, so sparse size classes merge into their neighbours.
    """
    sizes = [size for size in _BUCKET_SIZES if size < max_points] + [max_points]
    candidates = torch.tensor(sizes, device=chunk_size.device)
    size_class = torch.bucketize(chunk_size, candidates)
    counts = torch.bincount(size_class, minlength=len(sizes)).tolist()
    best = [0.0] + [float("inf")] * len(sizes)  # best[j]: classes < j covered, j - 1 chosen (0: none)
    previous = [0] * (len(sizes) + 1)
    for top in range(1, len(sizes) + 1):
        for below in range(top):
            chunks = sum(counts[below:top])
            cost = best[below] + (_BUCKET_OVERHEAD + chunks * sizes[top - 1] ** 2 if chunks else 0)
            if cost < best[top]:
                best[top], previous[top] = cost, below
    chosen = [0] * len(sizes)
    top = len(sizes)
    while top > 0:
        below = previous[top]
        chosen[below:top] = [sizes[top - 1]] * (top - below)
        top = below
    return torch.tensor(chosen, device=chunk_size.device)[size_class]


def partition_windows(
    positions: torch.Tensor,
    batch: torch.Tensor,
    num_clouds: int,
    sort_key: torch.Tensor,
    window_size: Sequence[float],
    grid_length: int,
    max_points: int,
    range_split_unit: float | None = None,
) -> WindowPartition:
    """Group points into windows and precompute what their position encoding needs.

    Args:
        positions: (N, 3) float window coordinates (x, y, z in m; or azimuth deg, polar deg, range m).
        batch: (N,) int64 cloud index.
        num_clouds: number of clouds.
        sort_key: (N,) int64 unique per point (the voxel key); orders points inside a window so
            that chunks do not depend on the point order.
        window_size: window extent per axis (same units as ``positions``).
        grid_length: quantisation cells per axis and window (G); quantisation step ``size / G``.
        max_points: largest chunk; larger windows are split into near-equal chunks.
        range_split_unit: when set, axis 2 uses :func:`exponential_split` of the coordinate
            difference with this unit (m) and tables of length 2G; otherwise 2G - 1.

    Returns:
        The partition, reusable by every attention call on these points.
    """
    n = positions.shape[0]
    device = positions.device
    size = torch.tensor(list(window_size), dtype=positions.dtype, device=device)
    scaled = (positions - _cloud_minimum(positions, batch, num_clouds)[batch]) / size  # in windows
    cell = torch.floor(scaled)
    quantised = torch.floor((scaled - cell) * grid_length).long().clamp_(0, grid_length - 1)
    cell = cell.long()
    if n and int(cell.max()) >= 1 << _WINDOW_BITS:
        raise ValueError(f"points span more than {1 << _WINDOW_BITS} windows of {list(window_size)} along an axis")

    window_key = (batch << (3 * _WINDOW_BITS)) | (cell[:, 0] << (2 * _WINDOW_BITS)) | (cell[:, 1] << _WINDOW_BITS) | cell[:, 2]
    order = torch.argsort(sort_key)
    order = order[torch.argsort(window_key[order], stable=True)]
    _, window_count = torch.unique_consecutive(window_key[order], return_counts=True)

    pieces = (window_count + max_points - 1) // max_points
    piece_window = torch.repeat_interleave(torch.arange(window_count.numel(), device=device), pieces)
    piece_rank = torch.arange(piece_window.numel(), device=device) - torch.repeat_interleave(torch.cumsum(pieces, 0) - pieces, pieces)
    base, extra = window_count[piece_window] // pieces[piece_window], window_count[piece_window] % pieces[piece_window]
    chunk_size = base + (piece_rank < extra).long()
    chunk_start = torch.cumsum(chunk_size, 0) - chunk_size
    capacity = _bucket_size(chunk_size, max_points)

    table_length = 2 * grid_length - 1 if range_split_unit is None else 2 * grid_length
    buckets = []
    valid_points = []
    for k in torch.unique(capacity).tolist():
        chosen = (capacity == k).nonzero().squeeze(1)
        for part in torch.split(chosen, max(1, BUCKET_MAX_PAIRS // (k * k))):
            slots = torch.arange(k, device=device)
            padding = slots.unsqueeze(0) >= chunk_size[part].unsqueeze(1)  # (B, K)
            start = chunk_start[part].unsqueeze(1)
            index = order[torch.where(padding, start, start + slots.unsqueeze(0))]
            range_rows = None
            if range_split_unit is not None:
                ranges = positions[index, 2]
                split = exponential_split(ranges.unsqueeze(2) - ranges.unsqueeze(1), range_split_unit)
                range_rows = (split + grid_length).clamp_(0, table_length - 1).to(torch.uint8)  # (B, K, K)
            key_bias = torch.zeros(padding.shape, dtype=torch.float32, device=device).masked_fill_(padding, float("-inf"))
            valid = (~padding).flatten().nonzero().squeeze(1)
            buckets.append(WindowBucket(index=index, key_bias=key_bias.unsqueeze(1), valid=valid, range_rows=range_rows))
            valid_points.append(index.flatten()[valid])
    restore = torch.empty(n, dtype=torch.int64, device=device)
    restore[torch.cat(valid_points)] = torch.arange(n, device=device)

    cells = quantised if range_split_unit is None else quantised[:, :2]
    return WindowPartition(
        buckets=tuple(buckets),
        cells=cells.contiguous(),
        restore=restore,
        grid_length=grid_length,
        table_length=table_length,
    )


def _bucket_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    one_hot: torch.Tensor,
    range_value: torch.Tensor | None,
    bucket: WindowBucket,
) -> torch.Tensor:
    """Attention inside the padded chunks of one bucket.

    Args:
        query: (H, N, D + AG [+ L]) per point: scaled query, its projections on the cell-axis
            tables per key cell, then (radial windows) its projections on the range table.
        key: (H, N, D + AG [+ L]) the same for the key.
        value: (H, N, D) values.
        one_hot: (N, AG) one-hot cell of each point per cell axis.
        range_value: (H, L, D) range value table, or None.
        bucket: the chunks.

    Returns:
        (H, V, D + AG [+ D]) per valid slot: attention output, attention mass per key cell, then
        (radial windows) the range value term.
    """
    h = query.shape[0]
    b, k = bucket.index.shape
    d = value.shape[2]
    cells = one_hot.shape[1]
    flat = bucket.index.flatten()
    q = query.index_select(1, flat).view(h, b, k, -1)
    kk = key.index_select(1, flat).view(h, b, k, -1)
    v = value.index_select(1, flat).view(h, b, k, d)
    c = one_hot.index_select(0, flat).view(1, b, k, cells)
    logits = q[..., :d] @ kk[..., :d].transpose(-1, -2)  # (H, B, K, K)
    logits = logits + q[..., d : d + cells] @ c.transpose(-1, -2)
    logits = logits + c @ kk[..., d : d + cells].transpose(-1, -2)
    logits = logits + bucket.key_bias.to(logits.dtype)
    if bucket.range_rows is not None:
        rows = bucket.range_rows.long().expand(h, b, k, k)
        logits = logits + torch.gather(q[..., d + cells :], -1, rows)
        logits = logits + torch.gather(kk[..., d + cells :], -1, rows.transpose(-1, -2)).transpose(-1, -2)
    weights = torch.softmax(logits, dim=-1)
    out = [weights @ v, weights @ c]
    if bucket.range_rows is not None:
        mass = weights.new_zeros((h, b, k, range_value.shape[1])).scatter_add_(-1, rows, weights)
        out.append(mass @ range_value.unsqueeze(1))
    return torch.cat(out, dim=-1).flatten(1, 2).index_select(1, bucket.valid)


def window_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    partition: WindowPartition,
    table_query: torch.Tensor,
    table_key: torch.Tensor,
    table_value: torch.Tensor,
) -> torch.Tensor:
    """Self-attention of every point with the points of its window chunk.

    The cell-axis terms of the encoding are folded into wider vectors: ``q_i . Tq[c_i - c_j + G - 1]``
    depends on the key only through its cell ``c_j``, so it is the dot product of a per-query
    vector over the G cells with the key's one-hot cell (likewise for the key term), and
    appending the one-hot cells to the values yields each query's attention mass per key cell,
    from which the value term follows. Only the range axis of radial windows is done pairwise.

    Args:
        query: (N, H, D) float, already scaled by 1 / sqrt(D).
        key: (N, H, D) float.
        value: (N, H, D) float.
        partition: windows of the N points (table length L).
        table_query, table_key, table_value: (L, 3, H, D) relative position tables.

    Returns:
        (N, H, D) attention output in point order.
    """
    length, g, axes = partition.table_length, partition.grid_length, partition.cell_axes
    if table_query.shape[0] != length:
        raise ValueError(f"RPE tables have {table_query.shape[0]} rows but the partition indexes {length}")
    n, h, d = query.shape
    query, key, value = query.transpose(0, 1), key.transpose(0, 1), value.transpose(0, 1)  # (H, N, D)
    query_on_table = torch.einsum("hnd,lahd->hnal", query, table_query)  # (H, N, 3, L)
    key_on_table = torch.einsum("hnd,lahd->hnal", key, table_key)
    query_rows = (partition.cells + g - 1).unsqueeze(-1) - torch.arange(g, device=query.device)  # (N, A, G): c_i - m + G - 1
    key_rows = (2 * g - 2 - query_rows).expand(h, n, axes, g)  # m - c_j + G - 1
    query_rows = query_rows.expand(h, n, axes, g)
    query_by_cell = torch.gather(query_on_table[:, :, :axes], -1, query_rows).flatten(2)  # (H, N, A G)
    key_by_cell = torch.gather(key_on_table[:, :, :axes], -1, key_rows).flatten(2)
    one_hot = query.new_zeros((n, axes, g)).scatter_(-1, partition.cells.unsqueeze(-1), 1.0).flatten(1)  # (N, A G)
    query_side, key_side = [query, query_by_cell], [key, key_by_cell]
    range_value = None
    if partition.has_range_axis:
        query_side.append(query_on_table[:, :, 2])
        key_side.append(key_on_table[:, :, 2])
        range_value = table_value[:, 2].transpose(0, 1)  # (H, L, D)
    query_side, key_side = torch.cat(query_side, dim=-1), torch.cat(key_side, dim=-1)
    outputs = [_bucket_attention(query_side, key_side, value, one_hot, range_value, bucket) for bucket in partition.buckets]
    out = torch.cat(outputs, dim=1).index_select(1, partition.restore)  # (H, N, D + A G [+ D])

    # value term of the cell axes: the attention mass on key cell m goes to table row c_i - m + G - 1
    mass_by_cell = out[..., d : d + axes * g].reshape(h, n, axes, g)
    rows = 2 * g - 1
    mass_by_row = mass_by_cell.new_zeros((h, n, axes, rows)).scatter_(-1, query_rows, mass_by_cell)
    cell_table = table_value[:rows, :axes].permute(2, 1, 0, 3).reshape(h, axes * rows, d)
    result = out[..., :d] + mass_by_row.flatten(2) @ cell_table
    if partition.has_range_axis:
        result = result + out[..., d + axes * g :]
    return result.transpose(0, 1)
