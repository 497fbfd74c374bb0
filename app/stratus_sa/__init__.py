"""STRATUS for real: pymust channel data, synthetic-aperture DAS with tracked poses, image quality.

Modules: `probe` (the pymust L11-5v, active sub-aperture, diverging-wave transmit), `scatterers`
(the B-mode phantom's wire and speckle as 3-D world point scatterers), `poses` (recorded sweep,
selection every Δs of travel, the seeded tracked-pose error model), `reconstruct` (simus RF at
the actual poses over each echo window, rf2iq, pymust dasmtx's DAS of a world grid in each tracked
frame, coherent sum), `quality`
(wire −6 dB widths, peak ratio, side lobes, cyst CNR, the phase model, PNGs).

probe = linear_probe("L11-5v", n_active=32)         # Verasonics L11-5v, 32 active elements
scat = phantom_scatterers(Phantom(seed=0), box_lo=..., box_hi=..., n_speckle=2000)
sweep = Sweep.from_trace(trace, columns, start=1.0)  # or Sweep(t, p_world, q_wxyz)
acq = acquire_sweep(probe, scat, sweep)              # poses every pitch of travel; simus → rf2iq
grid = WorldGrid.around(wire_point, R_world_probe, half_width=2e-3, half_depth=1e-3, spacing=25e-6)
recon = reconstruct(acq, grid, PoseErrorModel(axial_sigma_m=20e-6, seed=1))
quality = image_quality(recon)                        # JSON-able dict
write_images(recon, out_dir)                          # single.png, synthetic.png
"""

from .poses import (
    PoseErrorModel,
    Sweep,
    quat_to_matrix,
    rotvec_to_matrix,
    select_by_travel,
    tracked_poses,
)
from .probe import SOUND_SPEED, LinearProbe, linear_probe
from .quality import (
    cyst_cnr_db,
    echo_frequency,
    fwhm,
    image_quality,
    phase_model,
    sidelobe_db,
    wire_measures,
    write_images,
)
from .reconstruct import (
    Acquisition,
    Reconstruction,
    WorldGrid,
    acquire,
    acquire_sweep,
    beamform,
    das,
    echo_window,
    reconstruct,
    simulate_rf,
    transmit_distance,
)
from .scatterers import Scatterers, phantom_scatterers

__all__ = [
    "SOUND_SPEED",
    "Acquisition",
    "LinearProbe",
    "PoseErrorModel",
    "Reconstruction",
    "Scatterers",
    "Sweep",
    "WorldGrid",
    "acquire",
    "acquire_sweep",
    "beamform",
    "cyst_cnr_db",
    "das",
    "echo_window",
    "echo_frequency",
    "fwhm",
    "image_quality",
    "linear_probe",
    "phantom_scatterers",
    "phase_model",
    "quat_to_matrix",
    "reconstruct",
    "rotvec_to_matrix",
    "select_by_travel",
    "sidelobe_db",
    "simulate_rf",
    "tracked_poses",
    "transmit_distance",
    "wire_measures",
    "write_images",
]
