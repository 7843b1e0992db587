"""Board images: the texture the synthetic renderer samples and the printable target.

A board image has a white quiet zone of ``margin`` (board units) around the squares. Printed
targets are at true scale on an A4 page (portrait, landscape, or a larger page when the board does
not fit A4): the PDF page has exactly that size, the PNG carries its resolution (dpi) so that
printing at 100 % gives the stated square size. Squares are whole pixels, so the resolution is
the requested dpi rounded to that. Both show the spec and a scale bar to measure after printing.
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
A4_MM = (210.0, 297.0)
PAGE_MARGIN_MM = 15.0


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
    page, page_mm = _page(image.pixels, board, true_px_per_mm)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        from PIL import Image

        dpi_true = true_px_per_mm * MM_PER_INCH
        Image.fromarray(page, mode="L").save(out, dpi=(dpi_true, dpi_true))
    else:
        _save_pdf(page, true_px_per_mm, page_mm, out)
    spec = board.save(out.with_suffix(".yaml"))
    return [out, spec]


def _page(pixels: np.ndarray, board: BoardSpec, px_per_mm: float) -> tuple[np.ndarray, tuple[float, float]]:
    """The board centred on an A4 page (portrait, else landscape, else a page just large enough)
    with the spec text and a scale bar below it -> (page raster, (width, height) of the page, mm)."""
    lines = ["{bar:g} mm scale bar: print at 100 % (no fit to page), then measure it", board.describe(),
             "endostereo calibrate board"]
    scale = 0.09 * px_per_mm
    thick = max(1, int(round(0.1 * px_per_mm)))
    text_w = max(cv2.getTextSize(t.format(bar=50), cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] for t in lines)
    caption_mm = 6.0 + 5.0 * len(lines)
    h, w = pixels.shape
    need_w_mm = max(w, text_w) / px_per_mm + 2 * PAGE_MARGIN_MM
    need_h_mm = h / px_per_mm + caption_mm + 2 * PAGE_MARGIN_MM
    for page_w_mm, page_h_mm in (A4_MM, A4_MM[::-1], (need_w_mm, need_h_mm)):
        if need_w_mm <= page_w_mm and need_h_mm <= page_h_mm:
            break
    page = np.full((int(round(page_h_mm * px_per_mm)), int(round(page_w_mm * px_per_mm))), 255, np.uint8)
    x0 = (page.shape[1] - w) // 2
    y0 = int(round(PAGE_MARGIN_MM * px_per_mm))
    page[y0:y0 + h, x0:x0 + w] = pixels
    bar_mm = 50.0 if page_w_mm - 2 * PAGE_MARGIN_MM >= 60 else 10.0
    tx, ty = int(round(PAGE_MARGIN_MM * px_per_mm)), y0 + h + int(round(3 * px_per_mm))
    bar = (int(round(bar_mm * px_per_mm)), int(round(1.5 * px_per_mm)))
    cv2.rectangle(page, (tx, ty), (tx + bar[0] - 1, ty + bar[1] - 1), 0, thickness=-1)
    for i, text in enumerate(lines):
        y = ty + int(round((7.0 + 5.0 * i) * px_per_mm))
        cv2.putText(page, text.format(bar=bar_mm), (tx, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA)
    return page, (page_w_mm, page_h_mm)


def _save_pdf(page: np.ndarray, px_per_mm: float, page_mm: tuple[float, float], out: Path) -> None:
    """A PDF page of exactly ``page_mm``, the raster placed from its top-left corner at true scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h_mm, w_mm = page.shape[0] / px_per_mm, page.shape[1] / px_per_mm
    fig = plt.figure(figsize=(page_mm[0] / MM_PER_INCH, page_mm[1] / MM_PER_INCH))
    ax = fig.add_axes((0, 1 - h_mm / page_mm[1], w_mm / page_mm[0], h_mm / page_mm[1]))
    ax.imshow(page, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    fig.savefig(out, format="pdf", dpi=px_per_mm * MM_PER_INCH)
    plt.close(fig)
