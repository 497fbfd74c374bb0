"""Regions (where the gel is) and structures (what is inside it), as vectorised inside-tests.

Every shape answers for float32 world coordinate arrays x, y, z in [m] of one shape, and gives an
axis-aligned bounding box so that a phantom can skip shapes the image plane does not reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._validate import UltrasoundParameterError, non_negative, positive, vector3

Bounds = tuple[np.ndarray, np.ndarray]  # (lower corner, upper corner) in [m].


@dataclass(frozen=True)
class BoxRegion:
    """Axis-aligned box of gel, from corner lo to corner hi in [m] (world frame)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = vector3("lo", self.lo), vector3("hi", self.hi)
        if np.any(hi <= lo):
            raise UltrasoundParameterError(f"hi must exceed lo on every axis, got {lo} and {hi}")

    def bounds(self) -> Bounds:
        return np.array(self.lo), np.array(self.hi)

    def inside(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


@dataclass(frozen=True)
class CylinderX:
    """Cylinder along world x: axis through (y, z) = center_yz, x ∈ [x_min, x_max], in [m].

    Serves both as a region (the curved phantom) and as a structure (wire, transverse vessel).
    """

    center_yz: tuple[float, float]
    radius: float
    x_min: float
    x_max: float

    def __post_init__(self) -> None:
        positive("radius", self.radius, " m")
        if not self.x_max > self.x_min:
            raise UltrasoundParameterError(
                f"x_max must exceed x_min, got {self.x_min!r} and {self.x_max!r}"
            )

    def bounds(self) -> Bounds:
        cy, cz = self.center_yz
        r = self.radius
        return np.array([self.x_min, cy - r, cz - r]), np.array([self.x_max, cy + r, cz + r])

    def radial(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Squared distance from the axis in [m²], +inf beyond the end caps."""
        cy, cz = self.center_yz
        d2 = (y - np.float32(cy)) ** 2 + (z - np.float32(cz)) ** 2
        return np.where((x >= self.x_min) & (x <= self.x_max), d2, np.float32(np.inf))

    def inside(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.radial(x, y, z) <= np.float32(self.radius**2)


@dataclass(frozen=True)
class CylinderY:
    """Cylinder along world y: axis through (x, z) = center_xz, y ∈ [y_min, y_max], in [m]."""

    center_xz: tuple[float, float]
    radius: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        positive("radius", self.radius, " m")
        if not self.y_max > self.y_min:
            raise UltrasoundParameterError(
                f"y_max must exceed y_min, got {self.y_min!r} and {self.y_max!r}"
            )

    def bounds(self) -> Bounds:
        cx, cz = self.center_xz
        r = self.radius
        return np.array([cx - r, self.y_min, cz - r]), np.array([cx + r, self.y_max, cz + r])

    def radial(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Squared distance from the axis in [m²], +inf beyond the end caps."""
        cx, cz = self.center_xz
        d2 = (x - np.float32(cx)) ** 2 + (z - np.float32(cz)) ** 2
        return np.where((y >= self.y_min) & (y <= self.y_max), d2, np.float32(np.inf))

    def inside(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.radial(x, y, z) <= np.float32(self.radius**2)


@dataclass(frozen=True)
class Sphere:
    """Ball of radius [m] about center [m]."""

    center: tuple[float, float, float]
    radius: float

    def __post_init__(self) -> None:
        vector3("center", self.center)
        positive("radius", self.radius, " m")

    def bounds(self) -> Bounds:
        c = np.array(self.center)
        return c - self.radius, c + self.radius

    def radial(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Squared distance from the centre in [m²]."""
        cx, cy, cz = (np.float32(v) for v in self.center)
        return (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2

    def inside(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.radial(x, y, z) <= np.float32(self.radius**2)


Shape = BoxRegion | CylinderX | CylinderY | Sphere
Solid = CylinderX | CylinderY | Sphere


@dataclass(frozen=True)
class Structure:
    """A named inclusion: a solid with its own echogenicity and attenuation.

    Args:
        name: Unique name in its layout (tests and overlays look structures up by name).
        shape: The solid.
        echogenicity: Scatterer amplitude factor (tissue 1; 0 anechoic; ≫ 1 hyperechoic).
        attenuation: Attenuation coefficient in [dB/cm/MHz] (one way).
        wall: Wall thickness in [m] around the solid (a vessel wall); 0 for none.
        wall_echogenicity: Echogenicity of the wall.
        speckle: False for a specular reflector (a wire): its echo is a constant, coherent
            amplitude of `echogenicity`, not speckle, so it is reliably bright.
    """

    name: str
    shape: Solid
    echogenicity: float
    attenuation: float
    wall: float = 0.0
    wall_echogenicity: float = 1.0
    speckle: bool = True

    def __post_init__(self) -> None:
        non_negative(f"{self.name}.echogenicity", self.echogenicity)
        non_negative(f"{self.name}.attenuation", self.attenuation, " dB/cm/MHz")
        non_negative(f"{self.name}.wall", self.wall, " m")
        non_negative(f"{self.name}.wall_echogenicity", self.wall_echogenicity)

    def bounds(self) -> Bounds:
        lo, hi = self.shape.bounds()
        return lo - self.wall, hi + self.wall

    def paint(
        self,
        x: np.ndarray,
        y: np.ndarray,
        z: np.ndarray,
        maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> None:
        """Overwrite (echo, atten, coherent) in place where the points fall in this structure."""
        echo, atten, coherent = maps
        d2 = self.shape.radial(x, y, z)
        r = self.shape.radius
        if self.wall > 0:
            wall = d2 <= np.float32((r + self.wall) ** 2)
            echo[wall] = self.wall_echogenicity
            atten[wall] = self.attenuation
            coherent[wall] = 0.0
        core = d2 <= np.float32(r**2)
        echo[core] = self.echogenicity if self.speckle else 0.0
        coherent[core] = 0.0 if self.speckle else self.echogenicity
        atten[core] = self.attenuation
