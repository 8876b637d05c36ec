"""The magnetic world around the body: earth field, the source's coils, and optional disturbances.

Frames: the scenario's world frame W is X geographic north, Y west, Z up. The earth field points
``declination`` east of north (east is -Y) and ``inclination`` below the horizon. The tracker's global
frame G (DESIGN.md: X *magnetic* north) is W turned about Z so the field's horizontal part lies on +X:
v_G = Rz(declination) v_W (``EarthField.R_G_W``). With declination 0 the two coincide.

Disturbances (all fields in tesla, positions in metres, W frame):
- ``FerromagneticSphere``: a soft-iron sphere magnetised by the field at its centre (earth + coils):
  a sphere of relative permeability mu_r in a uniform field B0 carries the moment
  m = 4 pi a^3 / mu0 * (mu_r - 1) / (mu_r + 2) * B0 (Jackson 5.11), whose dipole field distorts both the
  compass heading and the coil pulses near it (it falls off as (a / d)^3).
- ``Magnet``: a stationary permanent dipole (a constant offset that depends on where the sensor is).
- ``CoilFailure``: a coil carries no current from ``start_s`` to ``end_s`` (open winding).
- ``Dropout``: an MTx delivers nothing from ``start_s`` to ``end_s`` (NaN rows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tracker.coil_model import MU0_T_M_PER_A, CoilSet


@dataclass(frozen=True)
class EarthField:
    """Default: Enschede 2006 (IGRF): 48.9 uT, inclination 67.3 deg, declination +0.2 deg (east)."""

    strength_T: float = 48.9e-6
    inclination_deg: float = 67.3
    declination_deg: float = 0.2

    def vector_W_T(self) -> np.ndarray:
        inc = math.radians(self.inclination_deg)
        dec = math.radians(self.declination_deg)
        h = self.strength_T * math.cos(inc)
        return np.array([h * math.cos(dec), -h * math.sin(dec), -self.strength_T * math.sin(inc)])

    @property
    def R_G_W(self) -> Rotation:
        """Rotation taking world (geographic-north) coordinates to the tracker's magnetic-north frame G."""
        return Rotation.from_euler("z", self.declination_deg, degrees=True)


def dipole_field_T(r_m: np.ndarray, moment_Am2: np.ndarray) -> np.ndarray:
    """Point-dipole field at offsets r (..., 3) from the dipole: mu0/(4 pi) (3 r (r.m)/|r|^5 - m/|r|^3)."""
    r = np.asarray(r_m, dtype=float)
    m = np.asarray(moment_Am2, dtype=float)
    r2 = np.sum(r * r, axis=-1, keepdims=True)
    rm = np.sum(r * m, axis=-1, keepdims=True)
    return MU0_T_M_PER_A / (4 * np.pi) * (3.0 * r * rm / r2**2.5 - m / r2**1.5)


@dataclass(frozen=True)
class FerromagneticSphere:
    center_m: tuple[float, float, float]
    radius_m: float
    relative_permeability: float = 1000.0

    def moment_Am2(self, applied_T: np.ndarray) -> np.ndarray:
        mu = self.relative_permeability
        return 4 * np.pi * self.radius_m**3 / MU0_T_M_PER_A * (mu - 1) / (mu + 2) * applied_T


@dataclass(frozen=True)
class Magnet:
    center_m: tuple[float, float, float]
    moment_Am2: tuple[float, float, float]


@dataclass(frozen=True)
class CoilFailure:
    coil: int
    start_s: float = 0.0
    end_s: float = math.inf


@dataclass(frozen=True)
class Dropout:
    sensor: str
    start_s: float = 0.0
    end_s: float = math.inf


class MagneticWorld:
    """Total field in W at given points: earth + the source's coils + disturbances."""

    def __init__(self, earth: EarthField, coils: CoilSet, disturbances: tuple = ()) -> None:
        self.earth = earth
        self.coils = coils
        self.spheres = [d for d in disturbances if isinstance(d, FerromagneticSphere)]
        self.magnets = [d for d in disturbances if isinstance(d, Magnet)]
        self._earth_W = earth.vector_W_T()

    def coil_field_W_T(
        self, p_W_m: np.ndarray, src_pos_W_m: np.ndarray, R_W_src: Rotation, currents_a: np.ndarray
    ) -> np.ndarray:
        """Field of all three coils (their currents summed: a decaying tail may overlap the next pulse)."""
        r_src = R_W_src.inv().apply(p_W_m - src_pos_W_m)
        b_src = np.zeros_like(r_src)
        for k in range(3):
            if np.any(currents_a[:, k] != 0.0):
                b_src += self.coils.field_T(r_src, k, currents_a[:, k])
        return R_W_src.apply(b_src)

    def field_W_T(
        self, p_W_m: np.ndarray, src_pos_W_m: np.ndarray, R_W_src: Rotation, currents_a: np.ndarray
    ) -> np.ndarray:
        """(T, 3) field at points p (T, 3) at T instants with the source pose and coil currents (T, 3)."""
        b = self._earth_W + self.coil_field_W_T(p_W_m, src_pos_W_m, R_W_src, currents_a)
        for mag in self.magnets:
            b = b + dipole_field_T(p_W_m - np.asarray(mag.center_m), np.asarray(mag.moment_Am2))
        for sph in self.spheres:
            c = np.broadcast_to(np.asarray(sph.center_m, dtype=float), p_W_m.shape)
            # the sphere is magnetised by everything but itself, evaluated at its centre
            applied = self._earth_W + self.coil_field_W_T(c, src_pos_W_m, R_W_src, currents_a)
            for mag in self.magnets:
                applied = applied + dipole_field_T(c - np.asarray(mag.center_m), np.asarray(mag.moment_Am2))
            b = b + dipole_field_T(p_W_m - c, sph.moment_Am2(applied))
        return b
