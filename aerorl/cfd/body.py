"""The plate as an immersed boundary: Lagrangian markers, the regularised delta, E and E^T.

The plate of chord c is a line of markers in the grid at angle ``phi``. Two layouts:

* ``midpoint`` (default): the chord is cut into n = round((c - 2 r h) / h) equal segments of
  length ds, one marker at the centre of each, each standing for its segment. The force sum
  F = -rho sum_k f_k ds is then the midpoint rule of the force integral over the chord, and the
  markers' total length n ds is the chord (r = 0). Nothing in it is fitted: it follows from the
  marker spacing ~h alone.
* ``ends``: n + 1 markers from edge to edge with spacing ds (the layout of protocol-1 servers),
  which weights a length c + ds.

``retraction`` r (in cells, default 0) moves both ends of the marker span r h inwards; 2 cells
with the ``ends`` layout is the first-generation solver's setting (docs/cfd.md, *Boundary
treatment*).

Interpolation E (grid edge velocities -> marker velocities) and spreading E^T use the 3-point
regularised delta of Roma, Peskin & Berger (1999), on the finest level only. Besides the moment
conditions it keeps sum_j delta(r - j)^2 constant, so the interaction of two markers does not
depend on where they sit in a cell: the property a body moving across the grid needs. (A 2-point
kernel and a tangential jump correction were solver settings up to commit 516c99b; the validation
study keeps their results: docs/cfd.md, *Boundary treatment*.)

Both act on a batch of plates at once: fields of shape (N, ...), marker values of shape (N, 2 nb)
ordered (x-components of all markers, then y-components).
"""

from __future__ import annotations

import math

import numpy as np

from aerorl.cfd.grid import NestedGrid


def roma_delta(r: np.ndarray) -> np.ndarray:
    """The 3-point regularised delta function of Roma, Peskin & Berger (1999), in units of h."""
    r = np.abs(r)
    out = np.zeros_like(r)
    a = r <= 0.5
    out[a] = (1.0 + np.sqrt(1.0 - 3.0 * r[a] ** 2)) / 3.0
    b = (r > 0.5) & (r <= 1.5)
    out[b] = (5.0 - 3.0 * r[b] - np.sqrt(np.maximum(0.0, 1.0 - 3.0 * (1.0 - r[b]) ** 2))) / 6.0
    return out


def marker_positions(chord: float, h: float, layout: str, retraction: float) -> tuple[np.ndarray, float]:
    """(arc-length positions s of the markers about mid-chord, the length ds each stands for)."""
    half = 0.5 * chord - retraction * h
    if layout == "midpoint":
        n = max(1, int(round(2 * half / h)))
        ds = 2 * half / n
        return -half + (np.arange(n) + 0.5) * ds, ds
    if layout == "ends":
        n = max(1, int(round(2 * half / h)))
        return np.linspace(-half, half, n + 1), 2 * half / n
    raise ValueError(f"unknown marker layout {layout!r}")


class PlateMarkers:
    """Markers of one plate on the finest level of ``grid`` and their interpolation operators.

    The delta's support reaches 1.5 h around the markers, so E and E^T are stored as dense
    matrices over a window of the grid around the plate: the node block ``window`` (rows i0:i1,
    columns j0:j1 of the finest level's interior nodes) whose vorticity a spread force can
    change, and the u- and v-edges around it.
    """

    def __init__(self, grid: NestedGrid, chord: float, phi: float, layout: str = "midpoint", retraction: float = 0.0):
        h = grid.h
        self.s, self.ds = marker_positions(chord, h, layout, retraction)
        self.nb = len(self.s)
        self.phi = phi
        self.bx, self.by = self.s * math.cos(phi), self.s * math.sin(phi)
        self.h = h
        gx, gy = grid.x[0], grid.y[0]
        wu = self._weights(gx, gy[:-1] + 0.5 * h)  # u at (x_i, y_j+1/2): (nb, nx + 1, ny)
        wv = self._weights(gx[:-1] + 0.5 * h, gy)  # v at (x_i+1/2, y_j): (nb, nx, ny + 1)
        iu, ju = np.nonzero(wu.any(axis=0))
        iv, jv = np.nonzero(wv.any(axis=0))
        # nodes whose curl a spread force reaches: u-edge (i, j+1/2) -> nodes (i, j), (i, j+1);
        # v-edge (i+1/2, j) -> nodes (i, j), (i+1, j)
        i0, i1 = min(iu.min(), iv.min()), max(iu.max(), iv.max() + 1) + 1
        j0, j1 = min(ju.min(), jv.min()), max(ju.max() + 1, jv.max()) + 1
        if i0 < 1 or j0 < 1 or i1 > grid.nx or j1 > grid.ny:
            raise ValueError("the plate's delta support reaches the finest level's boundary")
        self.window = (i0, i1, j0, j1)
        # u-edges (i0:i1, j0-1:j1) and v-edges (i0-1:i1, j0:j1) hold every non-zero weight
        self.Eu = np.ascontiguousarray(wu[:, i0:i1, j0 - 1:j1].reshape(self.nb, -1))
        self.Ev = np.ascontiguousarray(wv[:, i0 - 1:i1, j0:j1].reshape(self.nb, -1))
        assert np.isclose(self.Eu.sum(), wu.sum()) and np.isclose(self.Ev.sum(), wv.sum())

    def _weights(self, xe, ye):
        h = self.h
        wx = roma_delta((xe[None, :] - self.bx[:, None]) / h)
        wy = roma_delta((ye[None, :] - self.by[:, None]) / h)
        return wx[:, :, None] * wy[:, None, :]

    def velocity(self, psi0: np.ndarray) -> np.ndarray:
        """Fluid velocity at the markers, (N, 2 nb) in float64, from the finest streamfunction (N, ...)."""
        i0, i1, j0, j1 = self.window
        h, n = self.h, psi0.shape[0]
        # edge velocities of the window only: u = dpsi/dy on (i, j+1/2), v = -dpsi/dx on (i+1/2, j)
        pu = psi0[:, i0:i1, j0 - 1:j1 + 1].astype(np.float64)
        pv = psi0[:, i0 - 1:i1 + 1, j0:j1].astype(np.float64)
        u = (pu[:, :, 1:] - pu[:, :, :-1]).reshape(n, -1) / h
        v = -(pv[:, 1:, :] - pv[:, :-1, :]).reshape(n, -1) / h
        return np.concatenate([u @ self.Eu.T, v @ self.Ev.T], axis=1)

    def curl_of_spread(self, f: np.ndarray) -> np.ndarray:
        """curl(E^T f) on the window's nodes, (N, i1 - i0, j1 - j0), for f (N, 2 nb): zero elsewhere."""
        i0, i1, j0, j1 = self.window
        n, h, nb = f.shape[0], self.h, self.nb
        w = self.ds / (h * h)
        fx = (f[:, :nb] @ self.Eu).reshape(n, i1 - i0, j1 - j0 + 1) * w
        fy = (f[:, nb:] @ self.Ev).reshape(n, i1 - i0 + 1, j1 - j0) * w
        return (fy[:, 1:, :] - fy[:, :-1, :]) / h - (fx[:, :, 1:] - fx[:, :, :-1]) / h

    def total(self, f: np.ndarray) -> np.ndarray:
        """sum_k f_k ds per plate, (N, 2): the force the plate exerts on the fluid, per density."""
        nb = self.nb
        return self.ds * np.stack([f[:, :nb].sum(axis=1), f[:, nb:].sum(axis=1)], axis=1)

    def torque(self, f: np.ndarray) -> np.ndarray:
        """sum_k (r_k x f_k) ds per plate about mid-chord, (N,)."""
        nb = self.nb
        return self.ds * (f[:, nb:] @ self.bx - f[:, :nb] @ self.by)
