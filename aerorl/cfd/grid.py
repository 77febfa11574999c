"""Nested Cartesian grids of doubling spacing for the streamfunction-vorticity equations.

Level 0 is the finest grid (spacing h); level k has spacing h 2^k, the same number of cells
(nx, ny) and the same centre, so it covers a domain 2^k times larger. Vorticity ``omega`` and
streamfunction ``psi`` live on the nodes, arrays of shape (nx + 1, ny + 1) including the boundary
nodes. Velocities live on the cell edges (a staggered, MAC-like layout):

    u[i, j] = (psi[i, j+1] - psi[i, j]) / h      at (x_i, y_{j+1/2}),   shape (nx + 1, ny)
    v[i, j] = -(psi[i+1, j] - psi[i, j]) / h     at (x_{i+1/2}, y_j),   shape (nx, ny + 1)

so that the discrete curl of (u, v) at the nodes is exactly ``-L psi`` with L the 5-point
Laplacian. On each level the Dirichlet problems (Poisson for psi, implicit diffusion for omega)
are diagonal in the type-I discrete sine transform of the interior nodes; boundary values enter
the right-hand side. The coarsest level has psi = omega = 0 on its boundary (fluid at rest far
away, in the inertial frame); every finer level takes its boundary values from the next coarser
level by 4-point cubic interpolation along the edge. Where a finer level covers a coarser one,
the coarse values are replaced by the full-weighting average of the fine ones (``restrict``).

Every field may carry leading batch axes (N plates on the same grid: shape (N, nx + 1, ny + 1));
every operation acts on the last two axes. Everything is plain numpy on whole arrays, so it maps
one-to-one onto torch tensors.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from aerorl.errors import require


try:  # scipy.fft's own pocketfft, called without the dispatch layer (~0.1-0.3 ms a call)
    from scipy.fft._pocketfft.pypocketfft import dst as _pocketfft_dst
except ImportError:  # pragma: no cover - another scipy layout: the public function
    _pocketfft_dst = None


def dst2(a: np.ndarray) -> np.ndarray:
    """Orthonormal 2-D type-I sine transform (its own inverse) over the last two axes."""
    if _pocketfft_dst is not None and a.dtype in (np.float32, np.float64):
        # inorm=1 divides by sqrt(2 (n + 1)) per axis: with pocketfft's factor 2, the orthonormal DST-I
        return _pocketfft_dst(a, 1, (a.ndim - 2, a.ndim - 1), 1, None, 1)
    return sfft.dstn(a, type=1, norm="ortho", axes=(-2, -1), workers=1)


class NestedGrid:
    """Geometry and linear operators of ``levels`` nested grids.

    Args:
        nx, ny: cells per level in x and y (multiples of 4).
        h: finest spacing [m].
        levels: number of grids (>= 1).
        center: (xc, yc), centre of every level in the body (grid) frame [m]; the plate's mid-chord
            is the origin. Must be a multiple of h so that nodes of all levels coincide.
    """

    def __init__(self, nx: int, ny: int, h: float, levels: int, center=(0.0, 0.0)):
        require(nx % 4 == 0 and nx >= 8, "cfd.nx", "a multiple of 4, at least 8", nx)
        require(ny % 4 == 0 and ny >= 8, "cfd.ny", "a multiple of 4, at least 8", ny)
        require(levels >= 1, "cfd.levels", "an integer >= 1", levels)
        self.nx, self.ny, self.h, self.levels = int(nx), int(ny), float(h), int(levels)
        ic, jc = round(center[0] / h), round(center[1] / h)
        self.center = (ic * h, jc * h)
        self.hs = [h * 2 ** k for k in range(levels)]
        # node coordinates of every level
        self.x = [self.center[0] + (np.arange(nx + 1) - nx / 2) * hk for hk in self.hs]
        self.y = [self.center[1] + (np.arange(ny + 1) - ny / 2) * hk for hk in self.hs]
        # eigenvalues of the interior 5-point Laplacian (Dirichlet), per level
        mx = np.arange(1, nx)[:, None]
        my = np.arange(1, ny)[None, :]
        s = np.sin(np.pi * mx / (2 * nx)) ** 2 + np.sin(np.pi * my / (2 * ny)) ** 2
        self.lam = [-4.0 * s / hk ** 2 for hk in self.hs]
        self.inv_lam = [1.0 / lam for lam in self.lam]
        self._inv_lam_cast = {}

    # ------------------------------------------------------------------ fields
    def zeros(self, batch: tuple = (), dtype=np.float64) -> list[np.ndarray]:
        return [np.zeros((*batch, self.nx + 1, self.ny + 1), dtype=dtype) for _ in range(self.levels)]

    def shape(self):
        return (self.nx + 1, self.ny + 1)

    # ------------------------------------------------------------------ stencils
    @staticmethod
    def laplacian(a: np.ndarray, h: float) -> np.ndarray:
        """5-point Laplacian at the interior nodes, shape (nx - 1, ny - 1)."""
        return (a[..., 2:, 1:-1] + a[..., :-2, 1:-1] + a[..., 1:-1, 2:] + a[..., 1:-1, :-2]
                - 4.0 * a[..., 1:-1, 1:-1]) / (h * h)

    @staticmethod
    def add_boundary_term(out: np.ndarray, a: np.ndarray, c: float) -> None:
        """out += c * (boundary values of ``a`` next to each interior node), in place."""
        out[..., 0, :] += c * a[..., 0, 1:-1]
        out[..., -1, :] += c * a[..., -1, 1:-1]
        out[..., :, 0] += c * a[..., 1:-1, 0]
        out[..., :, -1] += c * a[..., 1:-1, -1]

    # ------------------------------------------------------------------ level coupling
    @staticmethod
    def _refine_line(seg: np.ndarray) -> np.ndarray:
        """Values at fine nodes along an edge from coarse values ``seg`` (one extra at each end)."""
        n = 2 * (seg.shape[-1] - 3) + 1
        out = np.empty((*seg.shape[:-1], n), dtype=seg.dtype)
        out[..., 0::2] = seg[..., 1:-1]
        out[..., 1::2] = (9.0 * (seg[..., 1:-2] + seg[..., 2:-1]) - (seg[..., :-3] + seg[..., 3:])) / 16.0
        return out

    def set_boundary_from_coarse(self, fine: np.ndarray, coarse: np.ndarray) -> None:
        """Fill the boundary nodes of a level from the next coarser level (in place)."""
        nx, ny = self.nx, self.ny
        i0, i1, j0, j1 = nx // 4, 3 * nx // 4, ny // 4, 3 * ny // 4
        fine[..., :, 0] = self._refine_line(coarse[..., i0 - 1:i1 + 2, j0])
        fine[..., :, -1] = self._refine_line(coarse[..., i0 - 1:i1 + 2, j1])
        fine[..., 0, :] = self._refine_line(coarse[..., i0, j0 - 1:j1 + 2])
        fine[..., -1, :] = self._refine_line(coarse[..., i1, j0 - 1:j1 + 2])

    def restrict(self, fine: np.ndarray, coarse: np.ndarray) -> None:
        """Overwrite the coarse nodes strictly inside the fine level by full weighting (in place)."""
        nx, ny = self.nx, self.ny
        s = 0.25 * (fine[..., :-2, :] + fine[..., 2:, :]) + 0.5 * fine[..., 1:-1, :]
        t = 0.25 * (s[..., :, :-2] + s[..., :, 2:]) + 0.5 * s[..., :, 1:-1]
        coarse[..., nx // 4 + 1:3 * nx // 4, ny // 4 + 1:3 * ny // 4] = t[..., 1::2, 1::2]

    def restrict_all(self, fields: list[np.ndarray]) -> None:
        for k in range(1, self.levels):
            self.restrict(fields[k - 1], fields[k])

    # ------------------------------------------------------------------ solvers
    def poisson(self, omega: list[np.ndarray], psi: list[np.ndarray] | None = None) -> list[np.ndarray]:
        """Solve -L psi = omega on every level, coarse to fine (psi = 0 on the outer boundary)."""
        if psi is None:
            psi = [np.zeros_like(w) for w in omega]
        for k in range(self.levels - 1, -1, -1):
            p = psi[k]
            if k == self.levels - 1:
                p[..., 0, :] = p[..., -1, :] = 0.0
                p[..., :, 0] = p[..., :, -1] = 0.0
            else:
                self.set_boundary_from_coarse(p, psi[k + 1])
            rhs = -omega[k][..., 1:-1, 1:-1]
            self.add_boundary_term(rhs, p, -1.0 / self.hs[k] ** 2)
            p[..., 1:-1, 1:-1] = dst2(dst2(rhs) * self.inv_lam_of(k, rhs.dtype))
        return psi

    def inv_lam_of(self, k: int, dtype) -> np.ndarray:
        """1 / eigenvalues of level k's Laplacian in the field precision (kept per dtype)."""
        key = (k, np.dtype(dtype).str)
        if key not in self._inv_lam_cast:
            self._inv_lam_cast[key] = self.inv_lam[k].astype(dtype)
        return self._inv_lam_cast[key]

    # ------------------------------------------------------------------ velocities
    @staticmethod
    def edge_velocities(psi: np.ndarray, h: float):
        """Edge velocities: u (nx+1, ny) at (i, j+1/2), v (nx, ny+1) at (i+1/2, j)."""
        return (psi[..., :, 1:] - psi[..., :, :-1]) / h, -(psi[..., 1:, :] - psi[..., :-1, :]) / h
