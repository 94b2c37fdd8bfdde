"""Which defects can be probed together: retinal windows, their greedy colouring, pixel owners.

Every row of P is a retinal sample; its *cell* is its place on the grid of retinal directions
(for an eye-box stack, row ``m`` of pupil block ``k`` has the cell of row ``m - k M``: all pupils
share one grid of directions). A pixel's *footprint* is the set of cells of the rows it feeds.

A defect's *window* in retinal space, ``Q_j``, is its footprint dilated by ``radius`` cells
(Chebyshev distance; ``None``: every cell). Its window in panel space is
``W_j = {free pixels p : footprint(p) is inside Q_j}``, the pixels it may move.

If same-coloured defects have disjoint ``Q``, one SART step ``G`` applied to a vector supported
on ``W_j`` (plus the defect itself) reaches only pixels whose footprint meets ``Q_j``, which lie
in no other ``W_i``: windowed responses of same-coloured defects never interact, so one probe
gives all their columns at once, each entry owned by exactly one defect (see
:func:`pixel_owners`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["row_cells", "pixel_footprints", "dilated_cells", "greedy_colouring", "pixel_owners"]


def row_cells(n_rows: int, grid_shape: tuple) -> np.ndarray:
    """Cell (index on the retinal grid) of every row of P, shape (M,) int64.

    Raises
    ------
    ValueError
        If ``n_rows`` is not a multiple of the grid size.
    """
    size = int(grid_shape[0]) * int(grid_shape[1])
    if size < 1 or n_rows % size:
        raise ValueError(f"P has {n_rows} rows, not a multiple of the retinal grid {tuple(grid_shape)}")
    return np.arange(n_rows, dtype=np.int64) % size


def pixel_footprints(adjoint: sp.csr_array, cells_of_rows: np.ndarray, n_cells: int):
    """Every pixel's footprint: the unique cells of the rows it feeds, pixel after pixel.

    Parameters
    ----------
    adjoint : scipy.sparse.csr_array, shape (n, M)
        P^T (rows are pixels); every row must hold at least one entry.
    cells_of_rows : ndarray of int, shape (M,)
        :func:`row_cells`.
    n_cells : int

    Returns
    -------
    cells : ndarray of int64, shape (F,)
        The cells, sorted within each pixel (an eye-box stack sees a pixel's cell from several
        pupils: stored once).
    starts : ndarray of int64, shape (n + 1,)
        Pixel p's cells are ``cells[starts[p]:starts[p + 1]]``.
    """
    n = adjoint.shape[0]
    pixel = np.repeat(np.arange(n, dtype=np.int64), np.diff(adjoint.indptr))
    keys = pixel * n_cells + cells_of_rows[adjoint.indices]
    keys.sort()  # a sort and a neighbour test: much faster than np.unique's hashing here
    keys = keys[np.concatenate(([True], keys[1:] != keys[:-1]))] if keys.size else keys
    owner_pixel, cells = np.divmod(keys, n_cells)
    starts = np.searchsorted(owner_pixel, np.arange(n + 1))
    return cells, starts.astype(np.int64)


def dilated_cells(cells: np.ndarray, grid_shape: tuple, radius: int | None) -> np.ndarray:
    """``cells`` dilated by ``radius`` on the grid (a square of side 2 radius + 1 around each).

    ``radius=None`` gives every cell of the grid (the exact, unwindowed response); an empty
    ``cells`` stays empty. Cells past the grid's edge are dropped, not wrapped.
    """
    gy, gx = (int(v) for v in grid_shape)
    if cells.size == 0:
        return cells.astype(np.int64)
    if radius is None:
        return np.arange(gy * gx, dtype=np.int64)
    cy, cx = np.divmod(np.asarray(cells, dtype=np.int64), gx)
    # A union of squares, painted on a bool canvas over their bounding box.
    y0, y1 = max(0, int(cy.min()) - radius), min(gy, int(cy.max()) + radius + 1)
    x0, x1 = max(0, int(cx.min()) - radius), min(gx, int(cx.max()) + radius + 1)
    canvas = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    for yc, xc in zip(cy.tolist(), cx.tolist()):
        canvas[max(y0, yc - radius) - y0:min(y1, yc + radius + 1) - y0,
               max(x0, xc - radius) - x0:min(x1, xc + radius + 1) - x0] = True
    by, bx = np.nonzero(canvas)
    return (by + y0) * gx + (bx + x0)


def greedy_colouring(cell_sets: list, n_cells: int) -> np.ndarray:
    """Colour sets of cells so that sets of one colour are pairwise disjoint.

    Greedy (Welsh and Powell): the largest sets first, each given the lowest colour none of whose
    sets meet it. The occupancy of 64 colours is one bit word per cell.

    Parameters
    ----------
    cell_sets : list of ndarray of int
        One window ``Q_j`` per defect; an empty set may take any colour (it gets 0).
    n_cells : int
        Size of the grid.

    Returns
    -------
    ndarray of int64, shape (len(cell_sets),)
        The colour of every set, from 0.
    """
    colours = np.zeros(len(cell_sets), dtype=np.int64)
    words: list[np.ndarray] = []  # words[i] bit b: colour 64 i + b occupies the cell
    order = sorted(range(len(cell_sets)), key=lambda j: -cell_sets[j].size)
    full = (1 << 64) - 1
    for j in order:
        cells = cell_sets[j]
        if cells.size == 0:
            continue
        for w, occupancy in enumerate(words):
            used = int(np.bitwise_or.reduce(occupancy[cells]))
            if used != full:
                bit = (~used & (used + 1)).bit_length() - 1
                break
        else:
            words.append(np.zeros(n_cells, dtype=np.uint64))
            w, bit = len(words) - 1, 0
        words[w][cells] |= np.uint64(1 << bit)
        colours[j] = 64 * w + bit
    return colours


def pixel_owners(labels: np.ndarray, pixel_cells: np.ndarray, segment_starts: np.ndarray) -> np.ndarray:
    """For each pixel, the label its whole footprint lies in, or -1.

    Parameters
    ----------
    labels : ndarray of int, shape (n_cells,)
        Label of every cell (the defect whose ``Q`` holds it), -1 for none.
    pixel_cells : ndarray of int, shape (F,)
        Every pixel's cells, pixel after pixel (every pixel has at least one):
        :func:`pixel_footprints`.
    segment_starts : ndarray of int, shape (n,)
        Where each pixel's cells start in ``pixel_cells``.

    Returns
    -------
    ndarray of int, shape (n,)
        ``labels`` of the pixel's cells where they all agree (and are not -1), else -1.
    """
    values = labels[pixel_cells]
    low = np.minimum.reduceat(values, segment_starts)
    high = np.maximum.reduceat(values, segment_starts)
    return np.where(low == high, low, -1)
