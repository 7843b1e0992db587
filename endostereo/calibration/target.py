"""Board images: the texture the synthetic renderer samples and the printable target.

A board image has a white quiet zone of ``margin`` (board units) around the squares. Printed
targets are at true scale: PDF pages are exactly board + margins in size, PNG files carry their
resolution (dpi) so that printing at 100 % gives the stated square size; both show the spec and a
scale bar to measure after printing.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec
from endostereo.errors import InputError

MM_PER_INCH = 25.4
_UNIT_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": MM_PER_INCH}


@dataclass(frozen=True)
class BoardImage:
    """A rendered board.

    Attributes:
        pixels: H x W uint8 gray (0 black, 255 white).
        px_per_unit: texture pixels per board unit.
        margin_px: width of the white quiet zone, px.
    """

    pixels: np.ndarray
    px_per_unit: float
    margin_px: int

    def texture_coords(self, board: BoardSpec, xy: np.ndarray) -> np.ndarray:
        """Board coordinates (..., 2) in board units -> continuous ``cv2.remap`` coordinates, px."""
        # Chessboard coordinates start at the first inner corner, one square in from the edge.
        origin = board.square_size if board.kind == "chessboard" else 0.0
        # -0.5: pixel i covers [i, i + 1) of the board raster but remap samples pixel centres at i.
        return self.margin_px + (np.asarray(xy) + origin) * self.px_per_unit - 0.5


def board_image(board: BoardSpec, px_per_unit: float, margin: float | None = None) -> BoardImage:
    """Render ``board`` with ``px_per_unit`` pixels per board unit and a white margin.

    Args:
        margin: quiet zone in board units; default one square (detectors need a white border).
    """
    margin = board.square_size if margin is None else float(margin)
    sx, sy = board.squares
    sq_px = board.square_size * px_per_unit
    if abs(sq_px - round(sq_px)) > 1e-6:
        raise ValueError(f"square of {sq_px} px: choose px_per_unit so that squares are whole pixels")
    sq_px = int(round(sq_px))
    margin_px = int(round(margin * px_per_unit))
    w, h = sx * sq_px, sy * sq_px
    if board.kind == "charuco":
        squares = board.cv_board().generateImage((w, h), marginSize=0, borderBits=1)
    else:
        yy, xx = np.mgrid[0:h, 0:w]
        black = ((xx // sq_px) + (yy // sq_px)) % 2 == 0
        squares = np.where(black, 0, 255).astype(np.uint8)
    pixels = cv2.copyMakeBorder(squares, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    return BoardImage(pixels, sq_px / board.square_size, margin_px)


def _unit_mm(board: BoardSpec) -> float:
    if board.units not in _UNIT_MM:
        raise InputError(f"cannot print a board in {board.units!r}; give its sizes in {', '.join(_UNIT_MM)}")
    return _UNIT_MM[board.units]


def write_target(board: BoardSpec, out: str | Path, dpi: float = 300.0) -> list[Path]:
    """Write a printable target (``.png`` or ``.pdf``, by suffix) and its spec ``<stem>.yaml``.

    Returns the paths written (target, spec).
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise InputError(f"target must end in .png or .pdf, got {out.name}")
    mm = _unit_mm(board)
    px_per_mm = dpi / MM_PER_INCH
    # Whole pixels per square, so every square prints the same size.
    sq_px = max(8, int(round(board.square_size * mm * px_per_mm)))
    image = board_image(board, sq_px / board.square_size)
    true_px_per_mm = image.px_per_unit / mm
    page = _with_caption(image.pixels, board, true_px_per_mm)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        import matplotlib.image as mpimg

        mpimg.imsave(out, page, cmap="gray", vmin=0, vmax=255, dpi=true_px_per_mm * MM_PER_INCH)
    else:
        _save_pdf(page, true_px_per_mm, out)
    spec = board.save(out.with_suffix(".yaml"))
    return [out, spec]


def _with_caption(pixels: np.ndarray, board: BoardSpec, px_per_mm: float) -> np.ndarray:
    """Add a strip below the board with the spec text and a 50 mm scale bar."""
    h, w = pixels.shape
    strip_h = int(round(14 * px_per_mm))
    strip = np.full((strip_h, w), 255, np.uint8)
    bar_mm = 50.0 if w / px_per_mm > 60 else 10.0
    x0, y0 = int(round(3 * px_per_mm)), int(round(2 * px_per_mm))
    bar_px = int(round(bar_mm * px_per_mm))
    cv2.rectangle(strip, (x0, y0), (x0 + bar_px - 1, y0 + int(round(1.5 * px_per_mm))), 0, thickness=-1)
    scale = 0.09 * px_per_mm
    thick = max(1, int(round(0.1 * px_per_mm)))
    lines = [f"{bar_mm:g} mm scale bar: print at 100 % (no fit-to-page)", board.describe()]
    for i, text in enumerate(lines):
        y = int(round((7.5 + 4.5 * i) * px_per_mm))
        cv2.putText(strip, text, (x0, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA)
    return np.vstack([pixels, strip])


def _save_pdf(page: np.ndarray, px_per_mm: float, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = page.shape
    fig = plt.figure(figsize=(w / px_per_mm / MM_PER_INCH, h / px_per_mm / MM_PER_INCH))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(page, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    fig.savefig(out, format="pdf", dpi=px_per_mm * MM_PER_INCH)
    plt.close(fig)
