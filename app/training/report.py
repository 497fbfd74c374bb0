"""An attempt's report: plots a person would rather look at than read, in one self-contained page.

Four figures (matplotlib, drawn off-screen with the Agg canvas: no display, no global pyplot
state, so reports can be made on any thread) and a strip of B-mode frames:

- path error against time, with the fixture's tolerance band;
- contact force against time, with the comfortable 2–15 N band and the 20 N warning line;
- the tip's path seen from above, against the planned path;
- the score breakdown, points against the maximum of each term;
- B-mode frames re-synthesised (app/ultrasound) at a few poses of the sweep;
- for a STRATUS exercise, the single-pose and synthetic-aperture images of the wire side by
  side, with their widths and the image terms' ratios (`app.training.images`), or "pending"
  while they are reconstructed (reload the page to see them: it never reloads itself, so that
  nothing moves under a reader or a browser test).

The page embeds every image as a ``data:`` URI: it needs nothing from any server (no CDN), so it
can be served as is, saved, or mailed.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.gridspec import SubplotSpec
from PIL import Image

from app.errors import ScanguideError
from app.rotations import quat_to_mat

from .scoring import FORCE_BAND_N, FORCE_LIMIT_N

#: Contact forces [N]: the comfortable band and the warning level shown on the force plot
#: (the scoring's own).
COMFORTABLE_FORCE = FORCE_BAND_N
WARNING_FORCE = FORCE_LIMIT_N

_DPI = 100
_SIZE = (6.4, 3.2)  # [in] of the time plots at _DPI


class ReportError(ScanguideError):
    """Report data that cannot be drawn (e.g. arrays of different lengths)."""


@dataclass(frozen=True)
class Term:
    """One line of a score breakdown."""

    name: str
    points: float
    maximum: float
    detail: str = ""


@dataclass(frozen=True)
class BModeFrame:
    """A B-mode image (rows = depth) at time ``t`` [s] of the attempt."""

    t: float
    pixels: np.ndarray


@dataclass(frozen=True)
class ImageSection:
    """The synthetic-aperture part of a STRATUS attempt's report.

    Attributes:
        state: "pending", "done", "failed" or "none" (no record: not finished, or scored
            before the image terms existed).
        single_png, synthetic_png: The images (done).
        rows: (label, value) lines of numbers (done).
        error: Why there is no image (failed).
    """

    state: str
    single_png: bytes | None = None
    synthetic_png: bytes | None = None
    rows: Sequence[tuple[str, str]] = ()
    error: str | None = None


@dataclass(frozen=True)
class ReportData:
    """Everything one report shows (SI units: s, m, N).

    Attributes:
        title: Heading, e.g. "Ana, stratus_line, guided".
        t: Sample times, shape (N,).
        path_error: Distance of the tip to the planned path at each sample, (N,).
        tip_xy: Tip position seen from above (world x, y), (N, 2).
        plan_xy: The planned path seen from above, (M, 2).
        force: Contact force, (N,).
        path_tolerance: The guiding fixture's tolerance (None: unguided, no band).
        score: The total, 0–100 (None: not scored).
        breakdown: The score's terms.
        frames: B-mode frames along the sweep.
        facts: Extra lines for the header (label, value), e.g. ("seed", "0").
        image: The synthetic-aperture section (STRATUS exercises), or None.
    """

    title: str
    t: np.ndarray
    path_error: np.ndarray
    tip_xy: np.ndarray
    plan_xy: np.ndarray
    force: np.ndarray
    path_tolerance: float | None = None
    score: float | None = None
    breakdown: Sequence[Term] = ()
    frames: Sequence[BModeFrame] = ()
    facts: Sequence[tuple[str, str]] = field(default_factory=tuple)
    image: ImageSection | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.t).shape[0] if np.ndim(self.t) == 1 else -1
        shapes = {
            "t": (np.shape(self.t), (n,)),
            "path_error": (np.shape(self.path_error), (n,)),
            "force": (np.shape(self.force), (n,)),
            "tip_xy": (np.shape(self.tip_xy), (n, 2)),
        }
        for name, (got, want) in shapes.items():
            if n < 2 or got != want:
                raise ReportError(
                    f"report {self.title!r}: {name} must have shape {want}, got {got}"
                )
        if np.ndim(self.plan_xy) != 2 or np.shape(self.plan_xy)[1] != 2:
            got = np.shape(self.plan_xy)
            raise ReportError(f"report {self.title!r}: plan_xy must have shape (M, 2), got {got}")


def _png(figure: Figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def _draw_error(ax: Axes, data: ReportData) -> None:
    ax.plot(data.t, np.asarray(data.path_error) * 1e3, color="#1f77b4", lw=1.2, label="tip")
    if data.path_tolerance is not None:
        tol = data.path_tolerance * 1e3
        ax.axhspan(0.0, tol, color="#2ca02c", alpha=0.15, label=f"tolerance {tol:.3g} mm")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to the planned path [mm]")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")


def _draw_force(ax: Axes, data: ReportData) -> None:
    lo, hi = COMFORTABLE_FORCE
    ax.axhspan(lo, hi, color="#2ca02c", alpha=0.15, label=f"comfortable {lo:g}–{hi:g} N")
    ax.axhline(
        WARNING_FORCE, color="#d62728", ls="--", lw=1.0, label=f"warning {WARNING_FORCE:g} N"
    )
    ax.plot(data.t, data.force, color="#ff7f0e", lw=1.2, label="contact force")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_ylim(bottom=0.0, top=max(WARNING_FORCE * 1.2, float(np.max(data.force)) * 1.1))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")


def _draw_path(ax: Axes, data: ReportData) -> None:
    plan = np.asarray(data.plan_xy) * 1e3
    tip = np.asarray(data.tip_xy) * 1e3
    ax.plot(plan[:, 0], plan[:, 1], color="#7f7f7f", lw=6, alpha=0.4, label="plan")
    ax.plot(tip[:, 0], tip[:, 1], color="#1f77b4", lw=1.2, label="tip")
    ax.plot(*tip[0], "o", color="#2ca02c", label="start")
    ax.plot(*tip[-1], "s", color="#d62728", label="end")
    ax.set_xlabel("world x [mm]")
    ax.set_ylabel("world y [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")


def error_figure(data: ReportData) -> bytes:
    """Path error [mm] against time [s], with the tolerance band."""
    figure = Figure(figsize=_SIZE, layout="constrained")
    _draw_error(figure.add_subplot(), data)
    return _png(figure)


def force_figure(data: ReportData) -> bytes:
    """Contact force [N] against time [s], with the comfortable band and the warning line."""
    figure = Figure(figsize=_SIZE, layout="constrained")
    _draw_force(figure.add_subplot(), data)
    return _png(figure)


def path_figure(data: ReportData) -> bytes:
    """The tip's path from above against the plan (world x, y in mm, equal axes)."""
    figure = Figure(figsize=(4.8, 4.8), layout="constrained")
    _draw_path(figure.add_subplot(), data)
    return _png(figure)


def score_figure(data: ReportData) -> bytes:
    """The breakdown: each term's points against its maximum."""
    figure = Figure(figsize=(6.4, 0.5 + 0.45 * max(1, len(data.breakdown))), layout="constrained")
    ax = figure.add_subplot()
    names = [term.name for term in data.breakdown] or ["(not scored)"]
    maxima = [term.maximum for term in data.breakdown] or [0.0]
    points = [term.points for term in data.breakdown] or [0.0]
    y = np.arange(len(names))[::-1]
    ax.barh(y, maxima, color="#dddddd", label="maximum")
    ax.barh(y, points, color="#1f77b4", label="points")
    for yi, p, m in zip(y, points, maxima, strict=True):
        ax.text(m, yi, f" {p:.1f} / {m:g}", va="center")
    ax.set_yticks(y, names)
    ax.set_xlabel("points")
    ax.set_xlim(0, max(maxima) * 1.3 if max(maxima) > 0 else 1)
    return _png(figure)


def bmode_png(frame: BModeFrame) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(frame.pixels, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def bmode_frames(
    t: np.ndarray,
    position: np.ndarray,
    wxyz: np.ndarray,
    force: np.ndarray,
    *,
    count: int = 4,
    seed: int = 0,
) -> list[BModeFrame]:
    """B-mode frames re-synthesised at ``count`` evenly spread samples in contact.

    Args:
        t: (N,) sample times [s]; position: (N, 3) tip positions [m]; wxyz: (N, 4) tip
            orientations; force: (N,) contact forces [N].
        seed: The phantom's seed (the live view's default is 0: the same tissue).
    """
    from app.ultrasound import MIN_CONTACT_FORCE, BModeImager, Phantom

    in_contact = np.flatnonzero(np.asarray(force) >= MIN_CONTACT_FORCE)
    if in_contact.size == 0 or count <= 0:
        return []
    picks = in_contact[np.linspace(0, in_contact.size - 1, min(count, in_contact.size)).astype(int)]
    imager = BModeImager(Phantom(seed=seed))
    frames = []
    for i in picks:
        pixels = imager.image_or_none(position[i], quat_to_mat(wxyz[i]), float(force[i]))
        if pixels is not None:
            frames.append(BModeFrame(t=float(t[i]), pixels=pixels))
    return frames


def figures(data: ReportData) -> dict[str, bytes]:
    """Every figure of the report as PNG bytes, by name."""
    return {
        "error": error_figure(data),
        "force": force_figure(data),
        "path": path_figure(data),
        "score": score_figure(data),
    }


#: The printable report: one A4 page, portrait [in], and the PNG's resolution [dots per inch].
A4_INCHES = (8.27, 11.69)
DOCUMENT_DPI = 110
#: The files `write_report` can write.
REPORT_FORMATS: tuple[str, ...] = ("html", "png", "pdf")


def _draw_header(ax: Axes, data: ReportData) -> None:
    ax.set_axis_off()
    score = "not scored" if data.score is None else f"{data.score:.1f} / 100"
    ax.text(0.0, 1.0, data.title, fontsize=14, fontweight="bold", va="top", wrap=True)
    ax.text(0.0, 0.55, score, fontsize=22, fontweight="bold", va="top", color="#1f77b4")
    facts = "   ·   ".join(f"{label}: {value}" for label, value in data.facts)
    ax.text(0.0, 0.05, facts, fontsize=9, va="bottom", color="#444444")


def _draw_score_table(ax: Axes, data: ReportData) -> None:
    ax.set_axis_off()
    ax.set_title("score breakdown", fontsize=10, loc="left")
    if not data.breakdown:
        ax.text(0.0, 0.9, "not scored", fontsize=10, va="top")
        return
    rows = [
        [term.name, f"{term.points:.1f}", f"{term.maximum:g}", term.detail]
        for term in data.breakdown
    ]
    total = sum(term.points for term in data.breakdown)
    rows.append(["total", f"{total:.1f}", f"{sum(t.maximum for t in data.breakdown):g}", ""])
    table = ax.table(
        cellText=rows,
        colLabels=["term", "points", "max", "measured"],
        colWidths=[0.34, 0.16, 0.12, 0.38],
        cellLoc="left",
        loc="upper center",
    )
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.3)
    for (row, _), cell in table.get_celld().items():
        cell.set_edgecolor("#cccccc")
        if row == 0 or row == len(rows):
            cell.set_text_props(fontweight="bold")


def _draw_frames(figure: Figure, spec: SubplotSpec, data: ReportData) -> None:
    frames = list(data.frames)
    if not frames:
        ax = figure.add_subplot(spec)
        ax.set_axis_off()
        ax.set_title("B-mode along the sweep", fontsize=10, loc="left")
        ax.text(0.0, 0.5, "No contact with the skin: no image.", fontsize=10)
        return
    grid = spec.subgridspec(1, len(frames))
    for i, frame in enumerate(frames):
        ax = figure.add_subplot(grid[0, i])
        # Square pixels (0.2 mm): drawn at aspect 1, the cysts stay round.
        ax.imshow(np.asarray(frame.pixels), cmap="gray", vmin=0, vmax=255, aspect="equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"t = {frame.t:.1f} s", fontsize=8)
        if i == 0:
            ax.set_title("B-mode along the sweep", fontsize=10, loc="left")


def report_document(data: ReportData) -> Figure:
    """The whole report on one A4 page (portrait), for PNG and PDF export.

    Header (title, total, facts), the score breakdown as a table (points of each term's
    maximum), the path from above against the plan, the path error [mm] against time [s] with
    the tolerance band, the contact force [N] against time with the comfortable 2–15 N band
    and the 20 N warning line, a strip of B-mode frames and, for a STRATUS attempt, its
    single-pose and synthetic-aperture images with their numbers. Drawn on its own Figure (no
    pyplot state): safe to make on any thread.
    """
    figure = Figure(figsize=A4_INCHES, layout="constrained")
    ratios = [0.8, 2.4, 1.6, 1.6, 1.5] + ([1.8] if data.image is not None else [])
    grid = figure.add_gridspec(len(ratios), 2, height_ratios=ratios)
    _draw_header(figure.add_subplot(grid[0, :]), data)
    _draw_score_table(figure.add_subplot(grid[1, 0]), data)
    path = figure.add_subplot(grid[1, 1])
    _draw_path(path, data)
    path.set_title("path from above", fontsize=10, loc="left")
    error = figure.add_subplot(grid[2, :])
    _draw_error(error, data)
    error.set_title("distance to the planned path", fontsize=10, loc="left")
    force = figure.add_subplot(grid[3, :])
    _draw_force(force, data)
    force.set_title("contact force", fontsize=10, loc="left")
    _draw_frames(figure, grid[4, :], data)
    if data.image is not None:
        _draw_image_section(figure, grid[5, :], data.image)
    return figure


def _draw_image_section(figure: Figure, spec: SubplotSpec, image: ImageSection) -> None:
    """The single-pose and synthetic-aperture images side by side (done), or why not."""
    pictures = [png for png in (image.single_png, image.synthetic_png) if png is not None]
    if image.state != "done" or not pictures:
        ax = figure.add_subplot(spec)
        ax.set_axis_off()
        ax.set_title("synthetic-aperture image of the wire", fontsize=10, loc="left")
        why = "pending: being reconstructed" if image.state == "pending" else image.error
        ax.text(0.0, 0.5, f"No image: {why or 'none'}.", fontsize=10)
        return
    grid = spec.subgridspec(1, len(pictures) + 1, width_ratios=[1.0] * len(pictures) + [0.9])
    for i, png in enumerate(pictures):
        ax = figure.add_subplot(grid[0, i])
        ax.imshow(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")))
        ax.set_axis_off()
        if i == 0:
            ax.set_title("synthetic-aperture image of the wire", fontsize=10, loc="left")
    ax = figure.add_subplot(grid[0, len(pictures)])
    ax.set_axis_off()
    lines = "\n".join(f"{label}: {value}" for label, value in image.rows)
    ax.text(0.0, 0.5, lines, fontsize=7, va="center")


def report_png(data: ReportData) -> bytes:
    """The report page (`report_document`) as a PNG, A4 at DOCUMENT_DPI."""
    buffer = io.BytesIO()
    report_document(data).savefig(buffer, format="png", dpi=DOCUMENT_DPI)
    return buffer.getvalue()


def report_pdf(data: ReportData) -> bytes:
    """The report page (`report_document`) as a one-page A4 PDF (vector plots)."""
    buffer = io.BytesIO()
    report_document(data).savefig(
        buffer,
        format="pdf",
        dpi=DOCUMENT_DPI,  # of the embedded B-mode images
        metadata={"Title": data.title, "Creator": "scanguide", "CreationDate": None},
    )
    return buffer.getvalue()


def check_formats(formats: Iterable[str]) -> tuple[str, ...]:
    """The report formats, each once, in order (raises ReportError naming a bad one)."""
    chosen: list[str] = []
    for fmt in formats:
        if fmt not in REPORT_FORMATS:
            raise ReportError(
                f"unknown report format {fmt!r}; valid formats: {list(REPORT_FORMATS)}"
            )
        if fmt not in chosen:
            chosen.append(fmt)
    if not chosen:
        raise ReportError(f"no report format given; valid formats: {list(REPORT_FORMATS)}")
    return tuple(chosen)


def _img(png: bytes, alt: str) -> str:
    encoded = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{encoded}">'


_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2rem; color: #222; max-width: 70rem; }
h1 { font-size: 1.5rem; margin-bottom: 0.2rem; }
.score { font-size: 2.5rem; font-weight: 600; }
table { border-collapse: collapse; margin: 1rem 0; }
td, th { padding: 0.25rem 0.75rem; border-bottom: 1px solid #ddd; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.figures img { max-width: 100%; margin: 0.5rem 0; }
.frames { display: flex; gap: 0.75rem; flex-wrap: wrap; }
.frames figure { margin: 0; }
.frames img { width: 12rem; image-rendering: pixelated; }
.sa { display: flex; gap: 1rem; flex-wrap: wrap; }
.sa figure { margin: 0; }
.sa img { width: 25rem; max-width: 100%; }
"""


def _image_html(image: ImageSection | None) -> str:
    """The synthetic-aperture section: the two images side by side and their numbers."""
    if image is None:
        return ""
    head = "<h2>Synthetic-aperture image of the wire</h2>"
    if image.state == "pending":
        return head + (
            '<p class="pending">Pending: the sweep is being reconstructed (pymust channel data, '
            "synthetic-aperture delay-and-sum); the image terms count 0 until it is done, "
            "seconds from now: reload the page to see them.</p>"
        )
    if image.state != "done":
        why = html.escape(image.error or "the reconstruction failed")
        scored = " The image terms score 0." if image.state == "failed" else ""
        return head + f'<p class="failed">No image: {why}.{scored}</p>'
    figures_html = "".join(
        f"<figure>{_img(png, alt)}<figcaption>{html.escape(alt)}</figcaption></figure>"
        for png, alt in (
            (image.single_png, "single pose"),
            (image.synthetic_png, "synthetic aperture"),
        )
        if png is not None
    )
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td class=num>{html.escape(v)}</td></tr>"
        for k, v in image.rows
    )
    return head + f'<div class="sa">{figures_html}</div><table>{rows}</table>'


def report_html(data: ReportData) -> str:
    """The whole report as one self-contained HTML page."""
    pictures = figures(data)
    facts = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in data.facts
    )
    rows = "".join(
        f"<tr><td>{html.escape(term.name)}</td><td class=num>{term.points:.1f}</td>"
        f"<td class=num>{term.maximum:g}</td><td>{html.escape(term.detail)}</td></tr>"
        for term in data.breakdown
    )
    score = "not scored" if data.score is None else f"{data.score:.1f} / 100"
    pending = data.image is not None and data.image.state == "pending"
    if pending and data.score is not None:
        score += " (image terms pending)"
    frames = (
        "".join(
            f"<figure>{_img(bmode_png(f), f'B-mode at {f.t:.1f} s')}"
            f"<figcaption>t = {f.t:.1f} s</figcaption></figure>"
            for f in data.frames
        )
        or "<p>No contact with the skin: no image.</p>"
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>{html.escape(data.title)}</title><style>{_STYLE}</style></head>
<body>
<h1>{html.escape(data.title)}</h1>
<p class="score">{score}</p>
<table>{facts}</table>
<h2>Score</h2>
<table><tr><th>term</th><th>points</th><th>of</th><th>what was measured</th></tr>{rows}</table>
<div class="figures">
{_img(pictures["score"], "score breakdown")}
<h2>Path</h2>
{_img(pictures["error"], "distance to the planned path against time")}
{_img(pictures["path"], "the path from above against the plan")}
<h2>Contact force</h2>
{_img(pictures["force"], "contact force against time")}
</div>
<h2>B-mode along the sweep</h2>
<div class="frames">{frames}</div>
{_image_html(data.image)}
</body></html>
"""


def write_report(data: ReportData, out_dir: Path, formats: Sequence[str] = ("html",)) -> list[Path]:
    """Write the report into ``out_dir`` in each of ``formats``; returns the paths written.

    Args:
        data: The report.
        out_dir: Folder to write into (created if missing).
        formats: Any of REPORT_FORMATS: ``"html"`` writes ``report.html`` and each figure as a
            PNG (``error.png``, …), ``"png"`` the A4 page ``report.png``, ``"pdf"`` ``report.pdf``.

    Raises:
        ReportError: An unknown format (nothing is written).
    """
    chosen = check_formats(formats)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for fmt in chosen:
        if fmt == "html":
            page = out_dir / "report.html"
            page.write_text(report_html(data), encoding="utf-8")
            written.append(page)
            for name, png in figures(data).items():
                path = out_dir / f"{name}.png"
                path.write_bytes(png)
                written.append(path)
        else:
            path = out_dir / f"report.{fmt}"
            path.write_bytes(report_png(data) if fmt == "png" else report_pdf(data))
            written.append(path)
    return written
