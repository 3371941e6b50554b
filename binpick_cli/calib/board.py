"""Calibration boards (the `target` frame) and their detection in an image.

Target frame: origin at the first inner corner, x along the board's `cols` direction, y along
`rows`, z = 0 on the board plane (into the board, as OpenCV's object points give it), metres.
Chessboard: `cols` x `rows` INNER corners (9x6 for OpenCV's sample board), detected with
findChessboardCornersSB (or the classic findChessboardCorners + cornerSubPix). ChArUco: `cols` x
`rows` SQUARES, OpenCV aruco's CharucoBoard; its (cols-1)x(rows-1) inner corners with ids.
Pixel coordinates are OpenCV's (centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binpick_cli.errors import InputError

KINDS = ("chessboard", "charuco")
DETECTORS = ("auto", "sb", "classic")


@dataclass(frozen=True)
class Board:
    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_5X5_250"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.cols < 2 or self.rows < 2:
            raise ValueError(f"size: expected at least 2x2, got {self.cols}x{self.rows}")
        if not self.square_m > 0:
            raise ValueError(f"square_m: expected > 0, got {self.square_m}")
        if self.kind == "charuco" and not 0 < self.marker_m < self.square_m:
            raise ValueError(f"marker_m: expected 0 < marker_m < square_m for a ChArUco board, got {self.marker_m}")

    @property
    def num_corners(self) -> int:
        return self.cols * self.rows if self.kind == "chessboard" else (self.cols - 1) * (self.rows - 1)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners (cols, rows)."""
        return (self.cols, self.rows) if self.kind == "chessboard" else (self.cols - 1, self.rows - 1)

    @property
    def symmetric(self) -> bool:
        """True when a 180-degree turn maps the pattern onto itself (a chessboard with cols + rows even),
        so that the corner order of a detection is ambiguous."""
        return self.kind == "chessboard" and (self.cols + self.rows) % 2 == 0

    def object_points(self) -> np.ndarray:
        """(M,3) inner-corner positions in the target frame, metres, z = 0; index r * cols + c."""
        if self.kind == "charuco":
            return np.asarray(self._charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([c.ravel() * self.square_m, r.ravel() * self.square_m, np.zeros(c.size)], axis=1)

    def flip_transform(self) -> np.ndarray:
        """T_target_from_target' of the 180-degree turn about the board centre (z kept) that maps the
        reversed corner order of a symmetric board onto the original."""
        w, h = (self.pattern_size[0] - 1) * self.square_m, (self.pattern_size[1] - 1) * self.square_m
        return np.array([[-1.0, 0, 0, w], [0, -1.0, 0, h], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])

    def _charuco(self):
        import cv2

        name = self.dictionary
        if not hasattr(cv2.aruco, name):
            raise ValueError(f"dictionary: unknown ArUco dictionary {name!r}")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, d)

    def to_doc(self) -> dict:
        doc = {"kind": self.kind, "cols": self.cols, "rows": self.rows, "square_m": self.square_m}
        if self.kind == "charuco":
            doc.update(marker_m=self.marker_m, dictionary=self.dictionary)
        return doc


def load(path: str | Path) -> Board:
    """A board YAML/JSON: {kind, cols, rows, square_m[, marker_m, dictionary]}."""
    from binpick_cli.formats.document import read_document

    doc = read_document(Path(path))
    if not isinstance(doc, dict):
        raise InputError("expected a mapping {kind, cols, rows, square_m[, marker_m, dictionary]}", file=path)
    for key in ("kind", "cols", "rows", "square_m"):
        if key not in doc:
            raise InputError("missing", file=path, field=key)
    unknown = set(doc) - {"kind", "cols", "rows", "square_m", "marker_m", "dictionary"}
    if unknown:
        raise InputError("unknown key", file=path, field=sorted(unknown)[0])
    for key in ("cols", "rows"):
        if isinstance(doc[key], bool) or not isinstance(doc[key], int):
            raise InputError(f"expected an integer, got {doc[key]!r}", file=path, field=key)
    for key in ("square_m", "marker_m"):
        if key in doc and (isinstance(doc[key], bool) or not isinstance(doc[key], (int, float))):
            raise InputError(f"expected a number in metres, got {doc[key]!r}", file=path, field=key)
    try:
        return Board(str(doc["kind"]), doc["cols"], doc["rows"], float(doc["square_m"]),
                     float(doc.get("marker_m", 0.0)), str(doc.get("dictionary", "DICT_5X5_250")))
    except ValueError as exc:
        field, _, rest = str(exc).partition(": ")
        raise InputError(rest or str(exc), file=path, field=field) from None


def detect(image_gray: np.ndarray, board: Board, detector: str = "auto") -> tuple[np.ndarray, np.ndarray] | None:
    """(corner ids (M',) int, corners (M',2) float64 OpenCV px) of the board in a grey image, None if
    not found. Chessboard: all corners or none; `detector` sb (findChessboardCornersSB), classic
    (findChessboardCorners + cornerSubPix 11x11, OpenCV's calibration sample) or auto (sb, then
    classic where sb finds nothing). ChArUco: the corners whose markers were seen (at least 6)."""
    import cv2

    g = np.asarray(image_gray)
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY)
    if g.dtype != np.uint8:
        g = np.clip(g, 0, 255).astype(np.uint8)
    if board.kind == "charuco":
        det = cv2.aruco.CharucoDetector(board._charuco())
        corners, ids, _, _ = det.detectBoard(g)
        if ids is None or len(ids) < 6:
            return None
        return np.asarray(ids, dtype=np.int64).reshape(-1), np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    size = board.pattern_size
    corners = None
    if detector in ("auto", "sb"):
        ok, c = cv2.findChessboardCornersSB(g, size, cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
        if ok:
            corners = c
    if corners is None and detector in ("auto", "classic"):
        ok, c = cv2.findChessboardCorners(g, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            corners = cv2.cornerSubPix(g, c, (11, 11), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    if corners is None:
        return None
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    return np.arange(len(corners)), corners
