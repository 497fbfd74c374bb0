"""Virtual ultrasound: seeded tissue-fixed phantoms and real-time B-mode images.

phantom = Phantom(seed=0)                      # both gel phantoms of the scene, FLAT_LAYOUT
imager = BModeImager(phantom)                  # 40 mm × 60 mm, 256 × 256, 5 MHz
frame = imager.image_or_none(p_world_tip, R_world_tip, contact_force=5.0)  # uint8 or None
"""

from ._validate import UltrasoundParameterError
from .bench import R_SWEEP, bench_bmode
from .bmode import HEADROOM_DB, IMAGE_DEPTH, IMAGE_WIDTH, MIN_CONTACT_FORCE, BModeImager
from .phantom import (
    CURVED_LAYOUT,
    FLAT_LAYOUT,
    SCENE_LAYOUT,
    TISSUE_ATTENUATION,
    Layout,
    Phantom,
)
from .shapes import BoxRegion, CylinderX, CylinderY, Sphere, Structure
from .speckle import SpeckleField

__all__ = [
    "CURVED_LAYOUT",
    "FLAT_LAYOUT",
    "HEADROOM_DB",
    "IMAGE_DEPTH",
    "IMAGE_WIDTH",
    "MIN_CONTACT_FORCE",
    "R_SWEEP",
    "SCENE_LAYOUT",
    "TISSUE_ATTENUATION",
    "BModeImager",
    "BoxRegion",
    "CylinderX",
    "CylinderY",
    "Layout",
    "Phantom",
    "SpeckleField",
    "Sphere",
    "Structure",
    "UltrasoundParameterError",
    "bench_bmode",
]
