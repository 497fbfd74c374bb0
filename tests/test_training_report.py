"""Attempt reports: figures that show what they claim, a self-contained page, B-mode frames
re-synthesised from a real closed-loop run's poses."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from app.exercise import load_exercise
from app.session import Session
from app.training.attempts import report_data
from app.training.report import (
    A4_INCHES,
    BModeFrame,
    ReportData,
    ReportError,
    Term,
    bmode_frames,
    check_formats,
    figures,
    report_document,
    report_html,
    report_pdf,
    report_png,
    write_report,
)
from app.training.store import TrainingStore

SCANGUIDE = [sys.executable, "-m", "app.cli"]
LINE_POINT = np.array([-0.45, -0.11])  # stratus_force's lateral line, world x-y (along y)


@pytest.fixture(scope="module")
def run() -> Session:
    session = Session.load("stratus_force", seed=0)
    session.run(3.0)
    return session


def _data(session: Session, **extra: object) -> ReportData:
    rec = session.recorder
    t = rec.column("t")
    tip = np.column_stack([rec.column(c) for c in ("tip_x", "tip_y", "tip_z")])
    wxyz = np.column_stack([rec.column(c) for c in ("qw", "qx", "qy", "qz")])
    force = rec.column("force_n")
    plan = np.array([[LINE_POINT[0], -0.14], [LINE_POINT[0], -0.05]])
    frames = bmode_frames(t, tip, wxyz, force, count=3)
    fields = dict(
        title="Ana <script>alert(1)</script>, stratus_force, guided",
        t=t,
        path_error=np.abs(tip[:, 0] - LINE_POINT[0]),
        tip_xy=tip[:, :2],
        plan_xy=plan,
        force=force,
        path_tolerance=2e-4,
        score=87.5,
        breakdown=[Term("path accuracy", 30.0, 35.0, "mean 0.1 mm"), Term("force", 20, 20)],
        frames=frames,
        facts=[("seed", "0")],
    )
    fields.update(extra)
    return ReportData(**fields)  # type: ignore[arg-type]


def _picture(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)


def test_figures_are_real_pictures(run: Session) -> None:
    pictures = figures(_data(run))
    assert set(pictures) == {"error", "force", "path", "score"}
    for name, png in pictures.items():
        assert png.startswith(b"\x89PNG"), name
        pixels = _picture(png)
        assert pixels.shape[0] > 100 and pixels.shape[1] > 300, name
        assert pixels.std() > 10, name  # axes, lines, labels: not a blank canvas


def test_the_force_plot_draws_the_comfortable_band_in_green(run: Session) -> None:
    png = figures(_data(run))["force"]
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    greenish = (rgb[..., 1] > rgb[..., 0] + 15) & (rgb[..., 1] > rgb[..., 2] + 15)
    assert greenish.mean() > 0.05  # the 2–15 N band covers a good part of the plot


def test_bmode_frames_come_from_the_poses_in_contact(run: Session) -> None:
    data = _data(run)
    assert len(data.frames) == 3
    for frame in data.frames:
        assert frame.pixels.dtype == np.uint8 and frame.pixels.std() > 5  # speckle, not flat
    # Without contact there is no image, as in the live view.
    rec = run.recorder
    t = rec.column("t")
    none = bmode_frames(t, np.zeros((t.size, 3)), np.tile([1.0, 0, 0, 0], (t.size, 1)), 0 * t)
    assert none == []


def test_the_page_is_self_contained_and_escapes_what_it_is_given(run: Session) -> None:
    page = report_html(_data(run))
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert len(re.findall(r'src="data:image/png;base64,', page)) == 4 + 3
    assert not re.search(r'(src|href)="(https?:)?//', page)  # nothing from elsewhere
    assert "87.5 / 100" in page and "path accuracy" in page and "mean 0.1 mm" in page
    unscored = report_html(_data(run, score=None, breakdown=(), frames=()))
    assert "not scored" in unscored and "no image" in unscored


def test_write_report_writes_the_page_and_the_figures(run: Session, tmp_path: Path) -> None:
    written = write_report(_data(run), tmp_path / "r")
    assert [p.name for p in written] == [
        "report.html",
        "error.png",
        "force.png",
        "path.png",
        "score.png",
    ]
    assert all(p.stat().st_size > 1000 for p in written)


def test_mismatched_arrays_are_refused_naming_the_field() -> None:
    t = np.linspace(0, 1, 10)
    good = dict(title="x", t=t, path_error=t, tip_xy=np.zeros((10, 2)), plan_xy=np.zeros((2, 2)))
    with pytest.raises(ReportError, match="force must have shape"):
        ReportData(**good, force=np.zeros(9))  # type: ignore[arg-type]
    with pytest.raises(ReportError, match="plan_xy"):
        ReportData(**{**good, "plan_xy": np.zeros(3)}, force=t)  # type: ignore[arg-type]
    frame = BModeFrame(t=0.0, pixels=np.zeros((4, 4), dtype=np.uint8))
    assert frame.pixels.shape == (4, 4)


# ----- the printable page: PNG and PDF ---------------------------------------------------------


def test_the_png_export_is_one_a4_page_with_every_part(run: Session) -> None:
    png = report_png(_data(run))
    image = Image.open(io.BytesIO(png))
    width, height = image.size
    assert (width, height) == (int(A4_INCHES[0] * 110), int(A4_INCHES[1] * 110))
    pixels = _picture(png)
    assert pixels.std() > 20  # text, plots and B-mode frames: not a blank page
    rgb = np.asarray(image.convert("RGB"), dtype=int)
    green = (rgb[..., 1] > rgb[..., 0] + 15) & (rgb[..., 1] > rgb[..., 2] + 15)
    assert green.mean() > 0.03  # the tolerance and force bands
    red = (rgb[..., 0] > 180) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
    assert red.sum() > 200  # the 20 N warning line and the end marker
    # The B-mode strip fills the bottom of the page with speckle (grey, varied).
    strip = pixels[int(height * 0.87) : int(height * 0.97)]
    assert strip.std() > 30


def test_the_document_lays_out_the_plots_the_report_promises(run: Session) -> None:
    figure = report_document(_data(run))
    labels = {ax.get_ylabel() for ax in figure.axes}
    assert {"distance to the planned path [mm]", "force [N]", "world y [mm]"} <= labels
    texts = [t.get_text() for ax in figure.axes for t in ax.texts]
    assert "87.5 / 100" in texts
    cells = [
        cell.get_text().get_text()
        for ax in figure.axes
        for table in ax.tables
        for cell in table.get_celld().values()
    ]
    assert {"path accuracy", "30.0", "35", "total", "50.0", "55"} <= set(cells)
    images = [ax for ax in figure.axes if ax.images]
    assert len(images) == 3  # one per B-mode frame
    unscored = report_document(_data(run, score=None, breakdown=(), frames=()))
    texts = [t.get_text() for ax in unscored.axes for t in ax.texts]
    assert "not scored" in texts and not any(ax.images for ax in unscored.axes)


def test_the_pdf_export_is_a_pdf_with_a_page(run: Session) -> None:
    pdf = report_pdf(_data(run))
    assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")
    assert len(re.findall(rb"/Type\s*/Page\b", pdf)) == 1
    (box,) = re.findall(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", pdf)
    assert (float(box[0]), float(box[1])) == pytest.approx((A4_INCHES[0] * 72, A4_INCHES[1] * 72))
    assert len(re.findall(rb"/Subtype\s*/Image", pdf)) >= 3  # the B-mode frames


def test_write_report_writes_each_format_asked_for(run: Session, tmp_path: Path) -> None:
    written = write_report(_data(run), tmp_path / "r", formats=("pdf", "png", "pdf"))
    assert [p.name for p in written] == ["report.pdf", "report.png"]
    assert written[0].read_bytes().startswith(b"%PDF")
    assert written[1].read_bytes().startswith(b"\x89PNG")
    with pytest.raises(ReportError, match=r"unknown report format 'jpg'.*'html', 'png', 'pdf'"):
        write_report(_data(run), tmp_path / "bad", formats=("png", "jpg"))
    assert not (tmp_path / "bad").exists()  # nothing is written
    with pytest.raises(ReportError, match="no report format"):
        check_formats([])


# ----- a stored attempt's report: its own overrides --------------------------------------------


@pytest.fixture(scope="module")
def records(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short scripted stratus_line attempts: as shipped, a wider line, no line."""
    path = tmp_path_factory.mktemp("report") / "records.db"
    base = ["run", "stratus_line", "--seconds", "1", "--trainee", "Ana", "--db", str(path)]
    assert main(base) == 0
    assert main([*base, "--set", "fixtures.lateral_line.eps=0.002"]) == 0
    assert main([*base, "--set", "fixtures.lateral_line.enabled=false"]) == 0
    return path


def test_the_report_draws_the_tolerance_the_attempt_ran_with(records: Path) -> None:
    with TrainingStore(records) as store:
        shipped, wider, off = (report_data(store, a.id, frames=1) for a in store.attempts())
        assert store.attempt(2).parameters["overrides"] == ["fixtures.lateral_line.eps=0.002"]
    shipped_tol = load_exercise("stratus_line").fixtures[0]["eps"]
    assert shipped.path_tolerance is not None and wider.path_tolerance is not None
    assert shipped.path_tolerance == pytest.approx(shipped_tol, rel=0.2)
    assert wider.path_tolerance == pytest.approx(0.002, rel=0.2)  # not the shipped 0.2 mm
    assert off.path_tolerance is None  # the line was off: no band


def test_report_cli_writes_png_and_pdf(
    records: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    command = [*SCANGUIDE, "report", "2", "--out", str(out), "--db", str(records)]
    done = subprocess.run(
        [*command, "--format", "png,pdf"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["report.pdf", "report.png"]
    assert (out / "report.pdf").read_bytes().startswith(b"%PDF")
    assert Image.open(out / "report.png").size[1] > 1000
    assert f"wrote {out / 'report.png'}" in done.stdout
    capsys.readouterr()
    assert main([*command[len(SCANGUIDE) :], "--format", "html", "--format", "docx"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "unknown report format 'docx'" in line and "html, png, pdf" in line
    assert sorted(p.name for p in out.iterdir()) == ["report.pdf", "report.png"]
