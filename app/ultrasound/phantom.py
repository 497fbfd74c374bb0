"""Seeded synthetic phantoms in world coordinates: gel regions, inclusions and tissue speckle.

The default layout sits under the STRATUS sweep of the flat gel block (skin at z = 0.100 m, sweep
along world y from −0.14 to −0.08 m at x = −0.45 m, probe pointing down, array along world +y), so
the image plane of the sweep is the world y–z plane x = −0.45 m. All coordinates in [m], world
frame (z up); depth = 0.100 − z below the skin.

Flat block `FLAT_LAYOUT` (gel x ∈ [−0.52, −0.38], y ∈ [−0.21, −0.01], z ∈ [0.05, 0.10]):

- `cyst_shallow`: anechoic sphere, r = 4 mm, centre (−0.45, −0.13, 0.085): depth 15 mm.
- `cyst_deep`: anechoic sphere, r = 5 mm, centre (−0.45, −0.09, 0.070): depth 30 mm.
- `wire`: nylon wire along world x, r = 0.3 mm, axis at y = −0.11, z = 0.080 (depth 20 mm): a
  specular (coherent, saturating) dot in the sweep plane, attenuating strongly: a shadow below.
- `vessel`: anechoic tube along world y, r = 2.5 mm with a 0.6 mm bright wall, axis at
  x = −0.45, z = 0.060 (depth 40 mm): a dark band across the sweep plane (long-axis view).
- `calcification`: bright sphere, r = 1.5 mm, centre (−0.45, −0.145, 0.090) (depth 10 mm),
  attenuating very strongly: a bright rim over a dark acoustic shadow.

The vessel runs along the sweep, so it is a band across every frame of the sweep; drifting out of
the sweep plane (|Δx| > 2.5 mm) makes it vanish, which is a visible cue for the operator.

Curved phantom `CURVED_LAYOUT` (cylinder r = 0.2 m along x through (y, z) = (0.22, −0.1),
x ∈ [−0.53, −0.37], top at (−0.45, 0.22, 0.100)): `curved_cyst`, anechoic r = 4 mm at
(−0.45, 0.22, 0.080) (depth 20 mm under the top), and `curved_wire` along x at y = 0.235,
z = 0.070. `SCENE_LAYOUT` holds both phantoms, as in `scenes/ur5_probe.xml`. The stands below
the gel give no echoes: outside every region the echogenicity and attenuation are 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ._validate import UltrasoundParameterError, non_negative
from .shapes import BoxRegion, CylinderX, CylinderY, Sphere, Structure
from .speckle import SpeckleField

TISSUE_ATTENUATION = 0.5  # [dB/cm/MHz], soft tissue and tissue-mimicking gel.

Region = BoxRegion | CylinderX


@dataclass(frozen=True)
class Layout:
    """Gel regions (their union is the phantom) and the structures inside, painted in order.

    Args:
        regions: Where there is gel; outside, no echoes and no attenuation.
        structures: Inclusions; later ones overwrite earlier ones where they overlap.
        skin_z: World height of the skin of the main region in [m] (for placing the probe).
        background_echogenicity: Echogenicity of plain gel (1 by definition of the scale).
        background_attenuation: Attenuation of plain gel in [dB/cm/MHz].
    """

    regions: tuple[Region, ...]
    structures: tuple[Structure, ...] = ()
    skin_z: float = 0.100
    background_echogenicity: float = 1.0
    background_attenuation: float = TISSUE_ATTENUATION

    def __post_init__(self) -> None:
        if not self.regions:
            raise UltrasoundParameterError("regions must hold at least one region, got ()")
        names = [s.name for s in self.structures]
        if len(set(names)) != len(names):
            raise UltrasoundParameterError(f"structure names must be unique, got {names}")
        non_negative("background_echogenicity", self.background_echogenicity)
        non_negative("background_attenuation", self.background_attenuation, " dB/cm/MHz")

    def __getitem__(self, name: str) -> Structure:
        for structure in self.structures:
            if structure.name == name:
                return structure
        raise KeyError(f"no structure {name!r}; known: {[s.name for s in self.structures]}")


_WIRE_ECHO = 60.0  # coherent; ≈ +30 dB over tissue after self-attenuation: saturates, as nylon.
_WIRE_ATTENUATION = 60.0  # [dB/cm/MHz]: ≈ 30 dB two-way at 5 MHz through the wire: a shadow.
_CALCIFICATION_ATTENUATION = 20.0  # [dB/cm/MHz]: ≈ 60 dB two-way across 3 mm: dark shadow.
_FLUID_ATTENUATION = 0.05  # [dB/cm/MHz]: cyst fluid; less than tissue → enhancement below.

FLAT_LAYOUT = Layout(
    regions=(BoxRegion(lo=(-0.52, -0.21, 0.05), hi=(-0.38, -0.01, 0.10)),),
    structures=(
        Structure(
            name="vessel",
            shape=CylinderY(center_xz=(-0.45, 0.060), radius=0.0025, y_min=-0.21, y_max=-0.01),
            echogenicity=0.0,
            attenuation=0.15,
            wall=0.0006,
            wall_echogenicity=3.0,
        ),
        Structure(
            name="cyst_shallow",
            shape=Sphere(center=(-0.45, -0.13, 0.085), radius=0.004),
            echogenicity=0.0,
            attenuation=_FLUID_ATTENUATION,
        ),
        Structure(
            name="cyst_deep",
            shape=Sphere(center=(-0.45, -0.09, 0.070), radius=0.005),
            echogenicity=0.0,
            attenuation=_FLUID_ATTENUATION,
        ),
        Structure(
            name="wire",
            shape=CylinderX(center_yz=(-0.11, 0.080), radius=0.0003, x_min=-0.52, x_max=-0.38),
            echogenicity=_WIRE_ECHO,
            attenuation=_WIRE_ATTENUATION,
            speckle=False,
        ),
        Structure(
            name="calcification",
            shape=Sphere(center=(-0.45, -0.145, 0.090), radius=0.0015),
            echogenicity=8.0,
            attenuation=_CALCIFICATION_ATTENUATION,
        ),
    ),
)

CURVED_LAYOUT = Layout(
    regions=(CylinderX(center_yz=(0.22, -0.1), radius=0.2, x_min=-0.53, x_max=-0.37),),
    structures=(
        Structure(
            name="curved_cyst",
            shape=Sphere(center=(-0.45, 0.22, 0.080), radius=0.004),
            echogenicity=0.0,
            attenuation=_FLUID_ATTENUATION,
        ),
        Structure(
            name="curved_wire",
            shape=CylinderX(center_yz=(0.235, 0.070), radius=0.0003, x_min=-0.53, x_max=-0.37),
            echogenicity=_WIRE_ECHO,
            attenuation=_WIRE_ATTENUATION,
            speckle=False,
        ),
    ),
)

SCENE_LAYOUT = Layout(
    regions=FLAT_LAYOUT.regions + CURVED_LAYOUT.regions,
    structures=FLAT_LAYOUT.structures + CURVED_LAYOUT.structures,
)


class Phantom:
    """A layout plus tissue speckle: what the probe sees at any world point.

    Args:
        layout: Regions and structures (default: both phantoms of the scene).
        seed: Seed of the speckle; same seed, same image.
        cell: Speckle lattice cell in [m] (scatterer correlation length).
    """

    def __init__(
        self, *, layout: Layout = SCENE_LAYOUT, seed: int = 0, cell: float = 1.5e-4
    ) -> None:
        self.layout = layout
        self.speckle = SpeckleField(seed=seed, cell=cell)
        self._region_corners = [_corners(*r.bounds()) for r in layout.regions]
        self._structure_corners = [_corners(*s.bounds()) for s in layout.structures]

    @property
    def seed(self) -> int:
        return self.speckle.seed

    def properties(
        self, x: np.ndarray, y: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Maps at world points (float32 arrays, [m]) of their shape, float32.

        Returns:
            (echogenicity of the speckle, attenuation in [dB/cm/MHz], coherent amplitude of
            specular reflectors).
        """
        x, y, z = (np.asarray(c, dtype=np.float32) for c in (x, y, z))
        everywhere = (slice(None),) * x.ndim
        return self._paint(x, y, z, lambda corners: everywhere)

    def sample_plane(
        self,
        *,
        origin: np.ndarray,
        axis_u: np.ndarray,
        axis_v: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
    ) -> tuple[list[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """World points and the maps of `properties` on a planar grid.

        Point (i, j) is origin + v[i] · axis_v + u[j] · axis_u. Each shape is evaluated only on
        the sub-grid that its bounding box can reach, so small inclusions cost little.

        Args:
            origin: Grid origin in [m], world frame.
            axis_u, axis_v: Orthonormal in-plane unit vectors (world frame).
            u, v: Ascending float32 coordinates along axis_u and axis_v in [m].

        Returns:
            ([x, y, z], (echogenicity, attenuation, coherent)), each (len(v), len(u)), float32.
        """
        xyz = [
            np.float32(origin[i])
            + v[:, None] * np.float32(axis_v[i])
            + u[None, :] * np.float32(axis_u[i])
            for i in range(3)
        ]
        normal = np.cross(axis_u, axis_v)

        def window(corners: np.ndarray) -> tuple[slice, slice] | None:
            d = corners - origin
            off = d @ normal
            if off.min() > 1e-6 or off.max() < -1e-6:
                return None  # the plane misses the box
            du, dv = d @ axis_u, d @ axis_v
            # One sample of slack each side: float32 points may round across the box faces.
            j0 = max(int(np.searchsorted(u, du.min())) - 1, 0)
            j1 = int(np.searchsorted(u, du.max(), side="right")) + 1
            i0 = max(int(np.searchsorted(v, dv.min())) - 1, 0)
            i1 = int(np.searchsorted(v, dv.max(), side="right")) + 1
            if j0 >= min(j1, u.size) or i0 >= min(i1, v.size):
                return None
            return slice(i0, i1), slice(j0, j1)

        x, y, z = xyz
        return xyz, self._paint(x, y, z, window)

    def _paint(
        self,
        x: np.ndarray,
        y: np.ndarray,
        z: np.ndarray,
        window: Callable[[np.ndarray], tuple[slice, ...] | None],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Background inside the regions, then each structure, each on its window only."""
        layout = self.layout
        gel = np.zeros(x.shape, dtype=bool)
        for region, corners in zip(layout.regions, self._region_corners, strict=True):
            w = window(corners)
            if w is not None:
                gel[w] |= region.inside(x[w], y[w], z[w])
        echo = gel * np.float32(layout.background_echogenicity)
        atten = gel * np.float32(layout.background_attenuation)
        coherent = np.zeros(x.shape, dtype=np.float32)
        for structure, corners in zip(layout.structures, self._structure_corners, strict=True):
            w = window(corners)
            if w is not None:
                structure.paint(x[w], y[w], z[w], (echo[w], atten[w], coherent[w]))
        # Structures never reach outside the gel.
        echo *= gel
        atten *= gel
        coherent *= gel
        return echo, atten, coherent


def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of the box [lo, hi]."""
    return np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), -1).reshape(-1, 3)
