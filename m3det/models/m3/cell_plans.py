"""Compiled index plans of the fusion's sparse cells (numba, CPU): which F_G cells the tracks write
(:func:`m3det.models.m3.fusion.reprojection_cells`) and which written cells each output cell of the sparse
convolution reads (:func:`m3det.models.m3.fusion.sparse_conv`).

A frame has a few dozen tracks and a few hundred written cells. The torch formulations of these plans are some
hundred small whole-tensor operations (windows, masks, unique, scatter), whose per-operation cost outweighs the
work; a loop over the cells takes microseconds once compiled. Both plans return the torch formulations' integers
exactly (same cells, same order): the box test uses the same float64 expressions, in the same order, on the cosines
and sines torch computed. The float work of the fusion stays in torch.
"""

from __future__ import annotations

import numpy as np

from m3det.geometry.compiled import _compiled

__all__ = ["footprint_plan_np", "sparse_conv_plan_np"]


@_compiled
def footprint_plan_np(x, y, length, width, cos, sin, centre_row, centre_col, batch, priority, footprint, half,
                      shape, origin, cell_size, batch_size):  # pragma: no cover - compiled
    """The cells the tracks write and the track that wins each.

    Args:
        x, y, length, width, cos, sin: ``[R]`` float64 box centres, BEV sizes and the cosine / sine of the yaws.
        centre_row, centre_col: ``[R]`` int64 ``I_BEV,t`` (written when inside the grid).
        batch: ``[R]`` int64 sample of each track; priority: ``[R]`` int64 distinct, the higher one wins a cell.
        footprint: also every cell whose centre lies inside the box's BEV rectangle (edges included), searched
            in a ``2 half + 1`` window around the centre cell slid into the grid.
        shape: (H, W); origin: (x0, y0); cell_size: (dx, dy).
    Returns:
        ``(cell [P], track [P])`` int64: the flat cells ``(b * H + row) * W + col`` (each once) and their winners,
        ordered by track, then row, then column.
    """
    H, W = shape
    x0, y0 = origin
    dx, dy = cell_size
    R = len(x)
    size_r, size_c = min(2 * half + 1, H), min(2 * half + 1, W)
    cap = R * (size_r * size_c + 1) if footprint else R
    cells = np.empty(cap, np.int64)  # row * W + col
    owner = np.empty(cap, np.int64)
    stamp = np.full(H * W, -1, np.int64)  # the last track that listed the cell
    n = 0
    for t in range(R):
        start = n
        r, c = centre_row[t], centre_col[t]
        if 0 <= r < H and 0 <= c < W:
            cells[n] = r * W + c
            owner[n] = t
            stamp[r * W + c] = t
            n += 1
        if footprint:
            row0 = min(max(int(np.floor((y[t] - y0) / dy)) - half, 0), H - size_r)
            col0 = min(max(int(np.floor((x[t] - x0) / dx)) - half, 0), W - size_c)
            hl, hw = length[t] / 2, width[t] / 2
            for i in range(size_r):
                row = row0 + i
                ry = y0 + (row + 0.5) * dy - y[t]
                for j in range(size_c):
                    col = col0 + j
                    rx = x0 + (col + 0.5) * dx - x[t]
                    u = cos[t] * rx + sin[t] * ry  # along the box's length
                    v = -sin[t] * rx + cos[t] * ry  # along its width
                    if abs(u) <= hl and abs(v) <= hw and stamp[row * W + col] != t:
                        cells[n] = row * W + col
                        owner[n] = t
                        stamp[row * W + col] = t
                        n += 1
        cells[start:n] = np.sort(cells[start:n])
    best = np.full(batch_size * H * W, -1, np.int64)
    for p in range(n):
        flat = batch[owner[p]] * H * W + cells[p]
        best[flat] = max(best[flat], priority[owner[p]])
    out_cell = np.empty(n, np.int64)
    out_track = np.empty(n, np.int64)
    m = 0
    for p in range(n):
        flat = batch[owner[p]] * H * W + cells[p]
        if best[flat] == priority[owner[p]]:
            out_cell[m] = flat
            out_track[m] = owner[p]
            m += 1
    return out_cell[:m], out_track[:m]


@_compiled
def sparse_conv_plan_np(cell, rows, num_rows, shape, batch_size, kernel):  # pragma: no cover - compiled
    """The output cells a ``kernel x kernel`` zero-padded convolution of a map non-zero only at ``cell [P]``
    (distinct flat cells ``(b * H + row) * W + col``) reaches, and what each reads at each tap.

    Returns:
        ``(target [Q], src [Q, kernel * kernel])`` int64: the reached cells ascending and, per tap (row-major over
        the kernel), the row of ``rows`` (``[P]``) its input cell holds, or ``num_rows`` for a zero input.
    """
    H, W = shape
    half = kernel // 2
    size = batch_size * H * W
    lookup = np.full(size, num_rows, np.int64)
    reached = np.zeros(size, np.bool_)
    for p in range(len(cell)):
        lookup[cell[p]] = rows[p]
        b, rem = divmod(cell[p], H * W)
        r, c = divmod(rem, W)
        for i in range(-half, half + 1):
            for j in range(-half, half + 1):
                if 0 <= r + i < H and 0 <= c + j < W:
                    reached[(b * H + r + i) * W + c + j] = True
    target = np.nonzero(reached)[0].astype(np.int64)
    src = np.full((len(target), kernel * kernel), num_rows, np.int64)
    for q in range(len(target)):
        b, rem = divmod(target[q], H * W)
        r, c = divmod(rem, W)
        tap = 0
        for i in range(-half, half + 1):  # output (r, c) reads input (r + i, c + j) at tap (i + half, j + half)
            for j in range(-half, half + 1):
                if 0 <= r + i < H and 0 <= c + j < W:
                    src[q, tap] = lookup[(b * H + r + i) * W + c + j]
                tap += 1
    return target, src
