"""Navier-Stokes solver for the free-flying plate and its socket coupling (docs/cfd.md).

- :mod:`aerorl.cfd.grid`: nested grids, sine-transform Poisson and diffusion solves.
- :mod:`aerorl.cfd.body`: the plate as an immersed boundary (markers, regularised delta, E, E^T).
- :mod:`aerorl.cfd.stepper`: the time steppers, one per diffusion scheme (explicit AB2,
  Crank-Nicolson), a time step in named stages: predictor, force solve, corrector.
- :mod:`aerorl.cfd.solver`: the immersed-boundary projection solver of N plates (``PlateSolver``,
  ``CfdParams``, shared ``Operators``).
- :mod:`aerorl.cfd.flow_cache`: initial flows computed once and kept on disk (validated, bounded).
- :mod:`aerorl.cfd.protocol`, :mod:`aerorl.cfd.server`, :mod:`aerorl.cfd.client`: the socket
  protocol of docs/cfd_protocol.md, the server (``python -m aerorl.cfd.server``) and the client
  physics object used by :class:`aerorl.envs.cfd.CfdGliderEnv`.
"""

from aerorl.cfd.solver import CfdParams, PlateSolver

__all__ = ["CfdParams", "PlateSolver"]
