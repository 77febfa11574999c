"""The quasi-steady low-order flat-plate model (Berger et al. 2024, Section 2.2)."""

from aerorl.quasi_steady.model import (
    PlateParams,
    QuasiSteadyPhysics,
    coefficients,
    derivatives,
)

__all__ = ["PlateParams", "QuasiSteadyPhysics", "coefficients", "derivatives"]
