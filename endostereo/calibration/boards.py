"""Calibration board specifications: chessboard and ChArUco.

Counting follows OpenCV, so numbers from other tools carry over:

* chessboard: ``cols`` x ``rows`` are INNER corners (OpenCV's sample board is 9 x 6; printed it
  has 10 x 7 squares);
* ChArUco: ``cols`` x ``rows`` are SQUARES (``cv2.aruco.CharucoBoard((cols, rows), ...)``); its
  corners are the (cols - 1) x (rows - 1) inner chessboard corners, id ``r * (cols - 1) + c``.

Board coordinates: x along ``cols``, y along ``rows``, z = 0 on the board, in the unit of
``square_size`` (mm unless ``units`` says otherwise).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import yaml

from endostereo.errors import InputError

BoardKind = Literal["chessboard", "charuco"]
SPEC_FORMAT = "endostereo-board"

#: Dictionaries offered by name; ``DICT_5X5_100`` is our default (robust bits, enough ids).
DICTIONARIES: tuple[str, ...] = tuple(
    sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
)


@dataclass(frozen=True)
class BoardSpec:
    """What is printed on the calibration target.

    Attributes:
        kind: "chessboard" or "charuco".
        cols, rows: inner corners (chessboard) or squares (ChArUco) across and down.
        square_size: side of one square, in ``units``.
        marker_size: side of the ArUco markers (ChArUco only), in ``units``.
        dictionary: ArUco dictionary name (ChArUco only), e.g. "DICT_5X5_100".
        legacy_pattern: ChArUco boards from OpenCV < 4.6 with an even number of rows start with a
            white square instead of a marker; set True for those.
        units: length unit of ``square_size`` / ``marker_size`` (and so of the baseline).
    """

    kind: BoardKind
    cols: int
    rows: int
    square_size: float
    marker_size: float | None = None
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False
    units: str = "mm"

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise InputError(f"unknown board kind {self.kind!r}: use chessboard or charuco")
        least = 2 if self.kind == "chessboard" else 3
        if int(self.cols) < least or int(self.rows) < least:
            what = "inner corners" if self.kind == "chessboard" else "squares"
            raise InputError(f"a {self.kind} needs at least {least} x {least} {what}, got {self.cols} x {self.rows}")
        if not self.square_size > 0:
            raise InputError(f"square size must be positive, got {self.square_size}")
        if self.kind == "charuco":
            if self.marker_size is None or not 0 < self.marker_size < self.square_size:
                raise InputError(
                    f"a ChArUco board needs 0 < marker size < square size ({self.square_size}), got {self.marker_size}"
                )
            if self.dictionary not in DICTIONARIES:
                raise InputError(f"unknown ArUco dictionary {self.dictionary!r}; e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250")
            needed = (self.cols * self.rows) // 2
            available = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
            if needed > available:
                raise InputError(f"a {self.cols} x {self.rows} ChArUco board needs {needed} markers; {self.dictionary} has {available}")

    # -- geometry ---------------------------------------------------------------------------
    @property
    def corner_grid(self) -> tuple[int, int]:
        """(across, down) count of the corners that are detected."""
        if self.kind == "chessboard":
            return int(self.cols), int(self.rows)
        return int(self.cols) - 1, int(self.rows) - 1

    @property
    def corner_count(self) -> int:
        nx, ny = self.corner_grid
        return nx * ny

    @property
    def squares(self) -> tuple[int, int]:
        """(across, down) squares of the printed board."""
        if self.kind == "chessboard":
            return int(self.cols) + 1, int(self.rows) + 1
        return int(self.cols), int(self.rows)

    @property
    def board_size(self) -> tuple[float, float]:
        """(width, height) of the printed squares area, in ``units``."""
        sx, sy = self.squares
        return sx * self.square_size, sy * self.square_size

    def object_points(self) -> np.ndarray:
        """(corner_count, 3) float64 board coordinates of every corner, indexed by corner id.

        Id order is OpenCV's for both kinds: row by row, x fastest.
        """
        nx, ny = self.corner_grid
        grid = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2).astype(np.float64)
        pts = np.zeros((nx * ny, 3))
        if self.kind == "charuco":
            # ChArUco corners start one square in from the board's outer edge.
            pts[:, :2] = (grid + 1.0) * self.square_size
        else:
            pts[:, :2] = grid * self.square_size
        return pts

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        """The OpenCV ChArUco board object (ChArUco only)."""
        if self.kind != "charuco":
            raise ValueError("only a ChArUco spec has a cv2.aruco board")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(
            (int(self.cols), int(self.rows)), float(self.square_size), float(self.marker_size), dictionary
        )
        board.setLegacyPattern(bool(self.legacy_pattern))
        return board

    def describe(self) -> str:
        """One line naming everything needed to reproduce the board."""
        w, h = self.board_size
        if self.kind == "chessboard":
            return (f"chessboard {self.cols} x {self.rows} inner corners ({self.squares[0]} x {self.squares[1]} squares), "
                    f"square {self.square_size:g} {self.units}, board {w:g} x {h:g} {self.units}")
        legacy = ", legacy pattern" if self.legacy_pattern else ""
        return (f"ChArUco {self.cols} x {self.rows} squares, square {self.square_size:g} {self.units}, "
                f"marker {self.marker_size:g} {self.units}, {self.dictionary}{legacy}, board {w:g} x {h:g} {self.units}")

    # -- persistence ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"format": SPEC_FORMAT, "version": 1, **asdict(self)}
        if self.kind == "chessboard":
            for key in ("marker_size", "dictionary", "legacy_pattern"):
                d.pop(key)
        return d

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"# {self.describe()}\n" + yaml.safe_dump(self.to_dict(), sort_keys=False))
        return path

    @classmethod
    def from_dict(cls, data: dict) -> "BoardSpec":
        fields = {k: v for k, v in data.items() if k not in ("format", "version")}
        try:
            return cls(**fields)
        except TypeError as exc:
            raise InputError(f"bad board spec: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> "BoardSpec":
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise InputError(f"cannot read board spec {path}: {exc}") from exc
        if not isinstance(data, dict) or data.get("format") != SPEC_FORMAT:
            raise InputError(f"{path} is not a board spec (no 'format: {SPEC_FORMAT}' key)")
        return cls.from_dict(data)
