"""From an exercise run to a synthetic-aperture reconstruction: `scanguide stratus EXERCISE`.

1. Run the exercise headless, guided (the file as it is) or freehand (the exercise's waypoint
   script swept by `app.operators.FreehandOperator`, with the guidance fixtures off).
2. Take the recorded tip poses from the exercise's `stratus.start` on (`Sweep.from_trace`), one
   every `spacing` of travel (`select_by_travel`, default one element pitch), and of those the
   ones that see the wire: within `window` of it along the sweep (default one active aperture).
3. Simulate the L11-5v's channel data at each actual pose (pymust simus) from the phantom's wire,
   beamform on a small world grid around the wire's crossing of the ideal sweep plane, with the
   tracked poses = actual + iid isotropic tracking error σ (seeded), and measure the images.
4. Write `stratus.json`, `single.png` and `synthetic.png`.

Freehand on `stratus_force`: the force law's surface fixture (`[force] fixture`, the contact at
the commanded indentation) and its force cap stay on: the force law is how the probe is in contact
at all, and a hand in contact presses too, with the skin pushing back. Only the guidance is off:
line, plane and beam-direction fixtures, and any other. On `stratus_line` every fixture is off,
the `skin` plane too.

The default sizes keep a run to seconds (a test): wire scatterers only, a 4 × 1.2 mm grid at
25 µm, and the poses within one aperture of the wire (≈ 65 at 0.3 mm). The JSON states the sizes.
The cyst CNR needs speckle, which costs ≈ 3 ms per scatterer per pose in simus: it is opt-in
(`n_speckle` > 0, `--speckle N`). Then a second acquisition, at the poses within one aperture of
`cyst_deep` (r = 5 mm, 30 mm deep, 20 mm along the sweep from the wire), images N speckle
scatterers on a 21 × 21 mm grid at 0.15 mm, and `single.cnr_db` / `synthetic.cnr_db` are its
CNR; without speckle they are null. Its images go to DIR/cyst/. Mind the count: a developed
speckle needs ≥ 10 scatterers per resolution cell (≈ 0.3 × 0.2 × 1 mm here: ≈ 40 000 in the
box, minutes per pose). With a few hundred the "speckle" is separate points, and the CNR then
measures how dark the cyst is between point echoes: the sharper synthetic image, with less
energy between its points, can score *lower* (measured with 400 on `stratus_line` guided:
single −3.2 dB, synthetic −10.0 dB). Compare CNRs between runs at the same count only.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import ExerciseError, UnknownNameError
from app.ultrasound import Phantom

from .poses import PoseErrorModel, Sweep, select_by_travel
from .probe import LinearProbe, linear_probe
from .quality import cyst_cnr_db, image_quality, write_images
from .reconstruct import WorldGrid, acquire, reconstruct
from .scatterers import phantom_scatterers

#: Operators of `run_stratus`: the exercise's own scripted hand with its fixtures, or freehand.
OPERATORS = ("guided", "freehand")
#: The phantom's wire (`app.ultrasound.phantom`): along world x at y = −0.11 m, z = 0.080 m.
WIRE_YZ = (-0.11, 0.080)
#: Half extents of the default image grid [m] (lateral, axial) and its pixel spacing [m].
GRID_HALF_WIDTH = 2e-3
GRID_HALF_DEPTH = 0.6e-3
GRID_SPACING = 25e-6
#: Wire scatterer spacing along its axis [m] (< λ/2 = 0.1 mm: a continuous wire).
WIRE_SPACING = 1e-4
#: The cyst of the CNR measure (`app.ultrasound.phantom`), and its grid's half extent and spacing.
CNR_CYST = "cyst_deep"
CNR_GRID_HALF = 10.5e-3
CNR_GRID_SPACING = 150e-6
#: Elevation margin of the scatterer box beyond the poses' elevation range [m] (the elevation
#: beam is ≈ 1 mm wide at the wire's 20 mm depth: 2.5 mm covers it).
ELEVATION_MARGIN = 2.5e-3


def check_tracking_error_um(value: float) -> float:
    """A tracking error σ [µm]: finite and ≥ 0.

    Raises:
        ExerciseError: Naming the bad value.
    """
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ExerciseError(f"tracking error must be a finite number ≥ 0 µm, got {value!r}")
    if value < 0:
        raise ExerciseError(f"tracking error must be a finite number ≥ 0 µm, got {value!r}")
    return float(value)


def _check_options(
    tracking_error_um: float, spacing_mm: float | None, window_mm: float | None
) -> float:
    """The tracking error σ [µm], once it and the spacing and window [mm] are checked."""
    sigma_um = check_tracking_error_um(tracking_error_um)
    for name, value in (("spacing", spacing_mm), ("window", window_mm)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ExerciseError(f"{name} must be a finite number > 0 mm, got {value!r}")
    return sigma_um


def _stage(
    progress: Callable[[float, str], None] | None, stage: str, lo: float = 0.0, hi: float = 1.0
) -> Callable[[float], None] | None:
    """A per-stage progress callback mapping the stage's 0..1 onto [lo, hi] of the whole."""
    if progress is None:
        return None
    return lambda fraction: progress(lo + (hi - lo) * fraction, stage)


def _check_operator(name: str) -> str:
    if name not in OPERATORS:
        raise UnknownNameError(f"unknown operator {name!r}; valid: {', '.join(OPERATORS)}")
    return name


def record_sweep(
    exercise: str | Path, *, operator: str = "guided", seed: int | None = None
) -> tuple[Any, Sweep, dict[str, Any]]:
    """Run the exercise headless and return (session, recorded sweep from stratus.start, info).

    Args:
        exercise: Exercise name or .toml path (it needs a `[stratus]` table).
        operator: "guided" (the file as is) or "freehand" (see the module docstring).
        seed: Operator seed (default: the exercise's).

    Raises:
        UnknownNameError: On an unknown operator.
        ExerciseError: If the exercise has no `[stratus]` table, or the operator no waypoint
            script (freehand).
    """
    from app.operators import freehand_operator
    from app.session import Session

    _check_operator(operator)
    session = Session.load(exercise, seed=seed)
    spec = session.exercise.stratus
    if not spec:
        raise ExerciseError(f"{session.exercise.source}: no [stratus] table: nothing to sweep")
    if operator == "freehand":
        session.operator = freehand_operator(
            session.exercise.operator,
            start_position=session.handle.position,
            start_wxyz=session.start_wxyz,
            seed=session.seed,
        )
        regulator = session.force_regulator
        # The force law's contact stays (see the module docstring); guidance goes.
        contact: set[str] = set()
        if regulator is not None:
            contact = {regulator.cap_fixture.name, str(session.exercise.force.get("fixture"))}
        for fixture in session.fixtures:
            fixture.enabled = fixture.name in contact
    t0 = time.perf_counter()
    session.run()
    run_s = time.perf_counter() - t0
    recorder = session.recorder
    start = float(spec.get("start", 0.0))
    sweep = Sweep.from_trace(recorder.array(), recorder.columns, start=start)
    info = {
        "start_s": start,
        "duration_s": session.duration,
        "recorded_poses": len(sweep),
        "fixtures_on": [f.name for f in session.fixtures if f.enabled],
        "run_s": run_s,
    }
    return session, sweep, info


def _deviation(
    sweep: Sweep, point: np.ndarray, direction: np.ndarray, R_ideal: np.ndarray
) -> dict[str, float]:
    """RMS and max of the poses' distance from the ideal line [mm] and tilt from R_ideal [deg]."""
    d = direction / np.linalg.norm(direction)
    rel = np.asarray(sweep.p_world_probe) - point
    perp = rel - np.outer(rel @ d, d)
    dist = np.linalg.norm(perp, axis=1)
    R = sweep.R_world_probe
    cos = (np.einsum("ij,nij->n", R_ideal, R) - 1.0) / 2.0
    tilt = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return {
        "line_rms_mm": float(np.sqrt(np.mean(dist**2))) * 1e3,
        "line_max_mm": float(dist.max()) * 1e3,
        "elevation_rms_mm": float(np.sqrt(np.mean((perp @ R_ideal[:, 1]) ** 2))) * 1e3,
        "axial_rms_mm": float(np.sqrt(np.mean((perp @ R_ideal[:, 2]) ** 2))) * 1e3,
        "tilt_rms_deg": float(np.sqrt(np.mean(tilt**2))),
        "tilt_max_deg": float(tilt.max()),
    }


def _box(
    p: np.ndarray, centre: np.ndarray, R_ideal: np.ndarray, *, lateral: float, axial: float
) -> tuple[np.ndarray, np.ndarray]:
    """World box [m] of scatterers: ±lateral, ±axial about `centre` in the ideal probe frame,
    and in elevation the poses' range plus the beam's width (ELEVATION_MARGIN)."""
    e = (p - centre) @ R_ideal[:, 1]
    local_lo = np.array([-lateral, e.min() - ELEVATION_MARGIN, -axial])
    local_hi = np.array([lateral, e.max() + ELEVATION_MARGIN, axial])
    corners = np.array(
        [[(local_lo, local_hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)]
    )
    world = centre + corners @ R_ideal.T
    return world.min(axis=0), world.max(axis=0)


def _near(
    recording: Sweep, centre: np.ndarray, direction: np.ndarray, spacing: float, window: float
) -> np.ndarray:
    """Indices of the poses every `spacing` of travel within `window` [m] of `centre` along
    the sweep's `direction`."""
    index = select_by_travel(recording, spacing)
    along = (np.asarray(recording.p_world_probe)[index] - centre) @ direction
    return index[np.abs(along) <= window]


def _cyst_cnr(
    probe: LinearProbe,
    recording: Sweep,
    *,
    point: np.ndarray,
    direction: np.ndarray,
    R_ideal: np.ndarray,
    spacing: float,
    window: float,
    n_speckle: int,
    errors: PoseErrorModel,
    seed: int,
    out: Path | None,
    workers: int | None = 1,
    progress: Callable[[float], None] | None = None,
) -> dict[str, Any]:
    """Single-pose and synthetic CNR [dB] of `CNR_CYST` in N speckle scatterers (see module)."""
    phantom = Phantom(seed=0)
    sphere = next(s.shape for s in phantom.layout.structures if s.name == CNR_CYST)
    radius = float(sphere.radius)  # type: ignore[union-attr]
    centre = np.asarray(sphere.center, dtype=float)  # type: ignore[union-attr]
    centre_plane = centre + (point - centre) @ R_ideal[:, 1] * R_ideal[:, 1]
    index = _near(recording, centre_plane, direction, spacing, window)
    if index.size < 2:
        return {"cyst": CNR_CYST, "poses": int(index.size), "single": None, "synthetic": None}
    sweep = recording.take(index)
    p = np.asarray(sweep.p_world_probe)
    half = CNR_GRID_HALF + 0.5e-3
    box_lo, box_hi = _box(p, centre_plane, R_ideal, lateral=half, axial=half)
    scatterers = phantom_scatterers(
        phantom, box_lo=box_lo, box_hi=box_hi, n_speckle=n_speckle, seed=seed
    )
    t0 = time.perf_counter()
    acq = acquire(
        probe,
        scatterers,
        sweep,
        velocity=recording.velocity[index],
        workers=workers,
        progress=None if progress is None else (lambda f: progress(0.9 * f)),
    )
    grid = WorldGrid.around(
        centre_plane,
        R_ideal,
        half_width=CNR_GRID_HALF,
        half_depth=CNR_GRID_HALF,
        spacing=CNR_GRID_SPACING,
    )
    single = int(np.argmin(np.abs((p - centre_plane) @ direction)))
    recon = reconstruct(acq, grid, errors, single_index=single)
    if out is not None:
        write_images(recon, out / "cyst")
    return {
        "cyst": CNR_CYST,
        "centre_world_m": centre.tolist(),
        "radius_m": radius,
        "poses": int(index.size),
        "scatterers": len(scatterers),
        "grid": {"rows": grid.shape[0], "cols": grid.shape[1], "spacing_m": CNR_GRID_SPACING},
        "single": cyst_cnr_db(recon.single, grid, centre, radius),
        "synthetic": cyst_cnr_db(recon.synthetic, grid, centre, radius),
        "seconds": time.perf_counter() - t0,
    }


def run_stratus(
    exercise: str | Path,
    *,
    operator: str = "guided",
    tracking_error_um: float = 0.0,
    seed: int = 0,
    spacing_mm: float | None = None,
    window_mm: float | None = None,
    n_speckle: int = 0,
    out: Path | str | None = None,
    workers: int | None = 1,
) -> dict[str, Any]:
    """Sweep an exercise, reconstruct its synthetic aperture, measure it; optionally write it.

    Args:
        exercise: Exercise name or .toml path with a `[stratus]` table.
        operator: "guided" or "freehand".
        tracking_error_um: iid isotropic tracking error σ per pose [µm] (≥ 0).
        seed: Seed of the run's operator and of the tracking error.
        spacing_mm: Pose spacing along the travel [mm] (> 0; default one element pitch).
        window_mm: Poses within this distance of the wire along the sweep [mm] (> 0; default
            one active aperture, 9.6 mm).
        n_speckle: Speckle scatterers of the cyst CNR measure (0: none, `cnr_db` null).
        out: Folder for stratus.json, single.png, synthetic.png (None: write nothing).
        workers: Processes simulating the poses (`acquire`; 1: this process; None: auto).

    Returns:
        The stratus.json content.

    Raises:
        ExerciseError: On a bad tracking error, spacing or window (named), or when no recorded
            pose sees the wire.
        UnknownNameError: On an unknown operator.
    """
    _check_operator(operator)
    sigma_um = _check_options(tracking_error_um, spacing_mm, window_mm)
    t_total = time.perf_counter()
    session, recording, info = record_sweep(exercise, operator=operator, seed=seed)
    result = reconstruct_recording(
        recording,
        stratus=session.exercise.stratus,
        R_world_ideal=np.asarray(session.R_world_start, dtype=float),
        tracking_error_um=sigma_um,
        seed=seed,
        spacing_mm=spacing_mm,
        window_mm=window_mm,
        n_speckle=n_speckle,
        out=out,
        source=str(session.exercise.source),
        workers=workers,
    )
    result = {"exercise": session.exercise.name, "operator": operator, **result}
    result["sweep"] = {**info, **result["sweep"]}
    result["timing_s"]["run"] = result["sweep"].pop("run_s")
    result["timing_s"]["total"] = time.perf_counter() - t_total
    if out is not None:
        (Path(out) / "stratus.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def reconstruct_recording(
    recording: Sweep,
    *,
    stratus: dict[str, Any],
    R_world_ideal: np.ndarray,
    tracking_error_um: float = 0.0,
    seed: int = 0,
    spacing_mm: float | None = None,
    window_mm: float | None = None,
    n_speckle: int = 0,
    out: Path | str | None = None,
    source: str = "recording",
    workers: int | None = 1,
    progress: Callable[[float, str], None] | None = None,
) -> dict[str, Any]:
    """Reconstruct and measure the synthetic aperture of an already recorded sweep.

    This is the part of `run_stratus` after the run: the live panel and the training report call
    it on a session's or an attempt's trace (`Sweep.from_trace`).

    Args:
        recording: The recorded tip poses from the exercise's `[stratus].start` on.
        stratus: The exercise's `[stratus]` table (`point`, `direction` of the ideal line).
        R_world_ideal: The ideal probe orientation along the line (the exercise's start).
        tracking_error_um, seed, spacing_mm, window_mm, n_speckle: As in `run_stratus`.
        out: Folder for single.png and synthetic.png (None: write nothing).
        source: Named in errors (the exercise file, or the attempt).
        workers: Processes simulating the poses (`acquire`).
        progress: Called with (fraction done 0..1, stage) as the poses are simulated and summed.

    Returns:
        The stratus.json content without the run's own fields (exercise, operator, run time).

    Raises:
        ExerciseError: On a bad tracking error, spacing or window (named), or when no recorded
            pose sees the wire.
    """
    sigma_um = _check_options(tracking_error_um, spacing_mm, window_mm)
    if not stratus:
        raise ExerciseError(f"{source}: no [stratus] table: nothing to reconstruct")
    if len(recording) < 2:
        raise ExerciseError(
            f"{source}: {len(recording)} recorded pose(s) from [stratus].start on: nothing to"
            " reconstruct"
        )
    point = np.asarray(stratus["point"], dtype=float)
    direction = np.asarray(stratus["direction"], dtype=float)
    direction = direction / np.linalg.norm(direction)
    R_ideal = np.asarray(R_world_ideal, dtype=float)  # the line's orientation, both operators
    probe = linear_probe("L11-5v", n_active=32)
    spacing = probe.pitch if spacing_mm is None else spacing_mm * 1e-3
    window = probe.aperture if window_mm is None else window_mm * 1e-3
    # The wire's crossing of the ideal sweep plane (the wire runs along world x).
    wire = np.array([point[0], WIRE_YZ[0], WIRE_YZ[1]])
    index = _near(recording, wire, direction, spacing, window)
    if index.size < 2:
        raise ExerciseError(
            f"{source}: {index.size} recorded pose(s) within {window * 1e3:g} mm"
            " of the wire along the sweep: nothing to reconstruct"
        )
    sweep = recording.take(index)
    velocity = recording.velocity[index]
    p = np.asarray(sweep.p_world_probe)
    # The pose nearest the wire is the single-pose image: the best one pose can do.
    single = int(np.argmin(np.abs((p - wire) @ direction)))

    box_lo, box_hi = _box(p, wire, R_ideal, lateral=15e-3, axial=10e-3)
    scatterers = phantom_scatterers(
        Phantom(seed=0), box_lo=box_lo, box_hi=box_hi, wire_spacing=WIRE_SPACING
    )
    t0 = time.perf_counter()
    # With speckle the cyst's acquisition follows: the wire's share of the progress is 1/3.
    share = 1.0 if n_speckle <= 0 else 1 / 3
    acq = acquire(
        probe,
        scatterers,
        sweep,
        velocity=velocity,
        workers=workers,
        progress=_stage(progress, "simulate", 0.0, 0.85 * share),
    )
    acquire_s = time.perf_counter() - t0
    grid = WorldGrid.around(
        wire, R_ideal, half_width=GRID_HALF_WIDTH, half_depth=GRID_HALF_DEPTH, spacing=GRID_SPACING
    )
    errors = PoseErrorModel(tracking_sigma_m=sigma_um * 1e-6, seed=seed)
    t0 = time.perf_counter()
    recon = reconstruct(
        acq,
        grid,
        errors,
        single_index=single,
        progress=_stage(progress, "beamform", 0.85 * share, share),
    )
    beamform_s = time.perf_counter() - t0
    quality = image_quality(recon)
    folder = None if out is None else Path(out)
    cnr: dict[str, Any] = {"cyst": None, "single": None, "synthetic": None}
    if n_speckle > 0:
        cnr = _cyst_cnr(
            probe,
            recording,
            point=point,
            direction=direction,
            R_ideal=R_ideal,
            spacing=spacing,
            window=window,
            n_speckle=n_speckle,
            errors=errors,
            seed=seed,
            out=folder,
            workers=workers,
            progress=_stage(progress, "cyst", share, 1.0),
        )
    quality["single"]["cnr_db"] = cnr["single"]
    quality["synthetic"]["cnr_db"] = cnr["synthetic"]

    result: dict[str, Any] = {
        "tracking_error_um": sigma_um,
        "seed": seed,
        "poses": quality["poses"],
        "single": quality["single"],
        "synthetic": quality["synthetic"],
        "reference": quality["reference"],
        "probe": probe.describe(),
        "pose_spacing_mm": spacing * 1e3,
        "window_mm": window * 1e3,
        "single_pose_index": single,
        "wire_world_m": wire.tolist(),
        "grid": {
            "rows": grid.shape[0],
            "cols": grid.shape[1],
            "spacing_m": GRID_SPACING,
            "half_width_m": GRID_HALF_WIDTH,
            "half_depth_m": GRID_HALF_DEPTH,
        },
        "scatterers": {
            "count": len(scatterers),
            "wire_spacing_m": WIRE_SPACING,
            "box_lo_m": box_lo.tolist(),
            "box_hi_m": box_hi.tolist(),
        },
        "cnr": {**cnr, "n_speckle": n_speckle},
        "pose_errors": errors.describe(),
        "sweep": {
            # Deviation of the reconstructed poses from the ideal line and orientation: known to
            # the tracking, so it costs the synthetic aperture nothing but coverage.
            "deviation": _deviation(sweep, point, direction, R_ideal),
            "lateral_extent_mm": float(np.ptp(p @ direction)) * 1e3,
        },
        "timing_s": {"acquire": acquire_s, "beamform": beamform_s},
    }
    if folder is not None:
        write_images(recon, folder)
    if progress is not None:
        progress(1.0, "done")
    return result
