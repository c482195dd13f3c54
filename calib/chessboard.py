"""Chessboard calibration with OpenCV: intrinsics of one imager, extrinsics of a rig.

Board frame (also the world frame of a rig calibrated with :func:`calibrate_rig`, as in CCM:
the board lies on the table, z up): the board lies at z = 0 and z points out of the printed
face; the origin is an inner corner whose diagonal outer corner square is black; x runs from it
along a row of ``pattern[0]`` inner corners and y = z x x along a column of ``pattern[1]``.
On a board whose ``cols + rows`` is odd (e.g. 9 x 6 inner corners) exactly one corner fits, and
:func:`find_chessboard_corners` orders the detected corners to match :func:`chessboard_points`
in this frame, whatever the view. A board with ``cols + rows`` even looks the same after a half
turn; only its intrinsics can be calibrated.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .camera import Camera, Intrinsics, Rig, View

__all__ = [
    "ChessboardNotFoundError",
    "IntrinsicsCalibration",
    "RigCalibration",
    "chessboard_points",
    "find_chessboard_corners",
    "calibrate_intrinsics",
    "calibrate_rig",
    "board_pose",
]

Distortion = Literal["none", "k1k2", "k1k2p1p2", "k1k2p1p2k3", "rational"]


class ChessboardNotFoundError(ValueError):
    """The board was not found in an image.

    Attributes
    ----------
    name : str
        The image (its key, or ``"image <index>"``).
    pattern : (int, int)
        Inner corners looked for.
    """

    def __init__(self, name: str, pattern: tuple[int, int], reason: str = "not found"):
        self.name = name
        self.pattern = tuple(pattern)
        self.reason = reason
        super().__init__(f"{name}: chessboard of {pattern[0]}x{pattern[1]} inner corners {reason}")


def _check_pattern(pattern: tuple[int, int]) -> tuple[int, int]:
    cols, rows = (int(p) for p in pattern)
    if cols < 2 or rows < 2:
        raise ValueError(f"pattern must have at least 2x2 inner corners, got {pattern}")
    if cols == rows:
        # A square grid has a quarter-turn symmetry: its corner order is ambiguous.
        raise ValueError(f"pattern {pattern} is square; use a board with cols != rows")
    return cols, rows


def chessboard_points(pattern: tuple[int, int], square_size: float) -> np.ndarray:
    """Inner corners of a chessboard in the board frame.

    Parameters
    ----------
    pattern : (int, int)
        ``(cols, rows)`` inner corners.
    square_size : float
        Side of a square, metres.

    Returns
    -------
    points : (cols * rows, 3) float
        Row by row: point ``j * cols + i`` is ``(i * s, j * s, 0)``.
    """
    cols, rows = _check_pattern(pattern)
    if not square_size > 0:
        raise ValueError(f"square_size must be positive, got {square_size}")
    j, i = np.mgrid[0:rows, 0:cols]
    return np.column_stack([i.ravel(), j.ravel(), np.zeros(i.size)]) * float(square_size)


def _gray(image: np.ndarray, name: str, pattern: tuple[int, int]) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        rgb = np.ascontiguousarray(img[..., :3])
        img = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if img.dtype == np.uint8 else rgb.mean(axis=2)
    if img.ndim != 2:
        raise ValueError(f"{name}: expected an (h, w) or (h, w, 3) image, got {np.shape(image)}")
    if img.dtype != np.uint8:
        # Float images in [0, 1] or 16-bit images: stretch to 8 bits for OpenCV's detector.
        f = img.astype(np.float64)
        lo, hi = np.nanmin(f), np.nanmax(f)
        if not hi > lo:
            raise ChessboardNotFoundError(name, pattern, "cannot be found in a constant image")
        img = np.round(255 * (f - lo) / (hi - lo)).astype(np.uint8)
    return np.ascontiguousarray(img)


def _sample(gray: np.ndarray, uv: np.ndarray) -> float:
    """Mean intensity in a 3x3 patch around each of ``uv (k, 2)``, averaged."""
    h, w = gray.shape
    vals = []
    for u, v in np.round(uv).astype(int):
        u0, u1 = np.clip([u - 1, u + 2], 0, w)
        v0, v1 = np.clip([v - 1, v + 2], 0, h)
        vals.append(gray[v0:v1, u0:u1].mean())
    return float(np.mean(vals))


def _canonical_order(corners: np.ndarray, gray: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """Reorder OpenCV's corners to match :func:`chessboard_points` (see the module docstring)."""
    grid = corners.reshape(rows, cols, 2)
    # Handedness: seen from the front, the board's +x then +y turn clockwise in the image
    # (v points down), so the 2D cross product of the two grid directions is negative.
    dx = grid[0, 1] - grid[0, 0]
    dy = grid[1, 0] - grid[0, 0]
    if dx[0] * dy[1] - dx[1] * dy[0] > 0:
        grid = grid[::-1]  # a mirrored order; flipping the rows fixes it
    if (cols + rows) % 2 == 1:
        # Square (1, 1) of the board, between inner corners (0,0) and (1,1), is black; its
        # neighbour along x is white. A half turn of the order swaps the two colours.
        centre_black = grid[:2, :2].reshape(-1, 2).mean(0)
        centre_white = grid[:2, 1:3].reshape(-1, 2).mean(0)
        if _sample(gray, centre_black[None]) > _sample(gray, centre_white[None]):
            grid = grid[::-1, ::-1]
    return grid.reshape(-1, 2)


def find_chessboard_corners(
    image: np.ndarray,
    pattern: tuple[int, int],
    *,
    name: str = "image",
    refine: bool = True,
) -> np.ndarray:
    """Detect the inner corners of a chessboard, to sub-pixel accuracy.

    Parameters
    ----------
    image : (h, w) or (h, w, 3) array
        Grayscale or RGB image.
    pattern : (int, int)
        ``(cols, rows)`` inner corners.
    name : str
        Names the image in errors.
    refine : bool
        Refine with ``cv2.cornerSubPix``.

    Returns
    -------
    corners : (cols * rows, 2) float
        Pixels, in the order of :func:`chessboard_points`.

    Raises
    ------
    ChessboardNotFoundError
        If OpenCV does not find the whole board.
    """
    import cv2

    cols, rows = _check_pattern(pattern)
    gray = _gray(image, name, (cols, rows))
    # A global threshold finds a clean board in milliseconds; adaptive thresholding copes with
    # uneven light but costs up to a second on a 1280x720 image, so it is the fallback.
    # (CALIB_CB_FAST_CHECK is not used: it rejects small, oblique boards that are there.)
    found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=0)
    if not found:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
    if not found or corners is None or len(corners) != cols * rows:
        raise ChessboardNotFoundError(name, (cols, rows))
    corners = corners.reshape(-1, 2).astype(np.float32)
    if refine:
        grid = corners.reshape(rows, cols, 2)
        spacing = min(
            np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
            np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
        )
        # The search window must stay inside the squares next to the corner.
        half = int(np.clip(np.floor(spacing * 0.4), 2, 11))
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        corners = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2), (half, half), (-1, -1), criteria)
        corners = corners.reshape(-1, 2)
    return _canonical_order(corners.astype(np.float64), gray, cols, rows)


def _named(images: Mapping[str, np.ndarray] | Sequence[np.ndarray]) -> list[tuple[str, np.ndarray]]:
    if isinstance(images, Mapping):
        return [(str(k), v) for k, v in images.items()]
    return [(f"image {i}", v) for i, v in enumerate(images)]


_DIST_FLAGS = {
    "none": ("CALIB_FIX_K1", "CALIB_FIX_K2", "CALIB_FIX_K3", "CALIB_ZERO_TANGENT_DIST"),
    "k1k2": ("CALIB_FIX_K3", "CALIB_ZERO_TANGENT_DIST"),
    "k1k2p1p2": ("CALIB_FIX_K3",),
    "k1k2p1p2k3": (),
    "rational": ("CALIB_RATIONAL_MODEL",),
}


@dataclass(frozen=True)
class IntrinsicsCalibration:
    """Result of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    intrinsics : Intrinsics
    rms : float
        Reprojection RMS over all corners of all used images (OpenCV's), pixels.
    per_image_rms : (k,) float
        Reprojection RMS of each used image, pixels.
    board_poses : tuple of ((3, 3) float, (3,) float)
        Board-to-camera ``(R, t)`` of each used image (metres).
    names : tuple of str
        The used images.
    skipped : tuple of str
        Images where the board was not found (only with ``on_missing="skip"``).
    corners : tuple of (n, 2) float
        The detected corners of each used image, pixels.
    """

    intrinsics: Intrinsics
    rms: float
    per_image_rms: np.ndarray
    board_poses: tuple[tuple[np.ndarray, np.ndarray], ...]
    names: tuple[str, ...]
    skipped: tuple[str, ...]
    corners: tuple[np.ndarray, ...]


def calibrate_intrinsics(
    images: Mapping[str, np.ndarray] | Sequence[np.ndarray],
    *,
    pattern: tuple[int, int],
    square_size: float,
    distortion: Distortion = "k1k2p1p2",
    fix_principal_point: bool = False,
    fix_aspect_ratio: bool = False,
    on_missing: Literal["raise", "skip"] = "raise",
) -> IntrinsicsCalibration:
    """Calibrate one imager from images of a chessboard in several poses.

    Parameters
    ----------
    images : mapping of name to image, or sequence of images
        ``(h, w)`` or ``(h, w, 3)`` arrays of one size; names appear in errors.
    pattern : (int, int)
        ``(cols, rows)`` inner corners.
    square_size : float
        Side of a square, metres.
    distortion : {"none", "k1k2", "k1k2p1p2", "k1k2p1p2k3", "rational"}
        Distortion coefficients to estimate (OpenCV's model; the others are held at 0).
    fix_principal_point : bool
        Keep the principal point at the image centre.
    fix_aspect_ratio : bool
        Estimate one focal length (``fx == fy``).
    on_missing : {"raise", "skip"}
        What to do with an image where the board is not found.

    Returns
    -------
    IntrinsicsCalibration

    Raises
    ------
    ChessboardNotFoundError
        With ``on_missing="raise"``, naming the first image without a board.
    ValueError
        If the images differ in size or fewer than 3 have a board.
    """
    import cv2

    if distortion not in _DIST_FLAGS:
        raise ValueError(f"distortion must be one of {list(_DIST_FLAGS)}, got {distortion!r}")
    named = _named(images)
    size = None
    used, skipped, corners = [], [], []
    for name, img in named:
        shape = np.shape(img)[:2]
        if size is None:
            size = shape
        elif shape != size:
            raise ValueError(f"{name}: size {shape[1]}x{shape[0]} differs from {size[1]}x{size[0]}")
        try:
            c = find_chessboard_corners(img, pattern, name=name)
        except ChessboardNotFoundError:
            if on_missing == "raise":
                raise
            skipped.append(name)
            continue
        used.append(name)
        corners.append(c)
    if len(used) < 3:
        raise ValueError(
            f"need at least 3 images with a detected board, got {len(used)} (not found: {skipped})"
        )
    h, w = size
    obj = chessboard_points(pattern, square_size).astype(np.float32)
    flags = 0
    for f in _DIST_FLAGS[distortion]:
        flags |= getattr(cv2, f)
    # Without CALIB_USE_INTRINSIC_GUESS OpenCV reads only the ratio fx / fy of this matrix (for
    # FIX_ASPECT_RATIO) and holds a fixed principal point at the image centre, (w - 1) / 2.
    K0 = np.eye(3)
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    n_dist = 8 if distortion == "rational" else 5
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj] * len(used),
        [c.astype(np.float32).reshape(-1, 1, 2) for c in corners],
        (w, h),
        K0,
        np.zeros(n_dist),
        flags=flags,
        criteria=criteria,
    )
    dist = np.asarray(dist, dtype=np.float64).ravel()[:n_dist]
    intr = Intrinsics(K=K, width=w, height=h, dist=dist)
    poses, per_image = [], []
    for c, rv, tv in zip(corners, rvecs, tvecs):
        R, _ = cv2.Rodrigues(rv)
        t = np.asarray(tv, dtype=np.float64).ravel()
        poses.append((R, t))
        uv, _ = Camera(intr, R, t).project(obj.astype(np.float64))
        per_image.append(np.sqrt(np.mean(np.sum((uv - c) ** 2, axis=1))))
    return IntrinsicsCalibration(
        intrinsics=intr,
        rms=float(rms),
        per_image_rms=np.array(per_image),
        board_poses=tuple(poses),
        names=tuple(used),
        skipped=tuple(skipped),
        corners=tuple(corners),
    )


@dataclass(frozen=True)
class RigCalibration:
    """Result of :func:`calibrate_rig`.

    Attributes
    ----------
    rig : Rig
        One view per image, each with the one imager calibrated; world = board frame.
    rms : Mapping[str, float]
        Reprojection RMS of the board corners in each view, pixels.
    corners : Mapping[str, (n, 2) float]
        The detected corners of each view, pixels.
    """

    rig: Rig
    rms: Mapping[str, float]
    corners: Mapping[str, np.ndarray]


def board_pose(
    corners: np.ndarray,
    intrinsics: Intrinsics,
    *,
    pattern: tuple[int, int],
    square_size: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Board-to-camera pose from detected corners (IPPE, then Levenberg-Marquardt).

    Parameters
    ----------
    corners : (n, 2) float
        Pixels, in the order of :func:`chessboard_points`.
    intrinsics : Intrinsics
    pattern : (int, int)
    square_size : float
        Metres.

    Returns
    -------
    R : (3, 3) float
    t : (3,) float
        Metres.
    rms : float
        Reprojection RMS, pixels.
    """
    import cv2

    obj = chessboard_points(pattern, square_size)
    corners = np.ascontiguousarray(corners, dtype=np.float64).reshape(-1, 2)
    if len(corners) != len(obj):
        raise ValueError(f"expected {len(obj)} corners for pattern {pattern}, got {len(corners)}")
    K, dist = intrinsics.K, intrinsics.dist
    ok, rvec, tvec = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("solvePnP failed on the board corners")
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    rvec, tvec = cv2.solvePnPRefineLM(obj, corners, K, dist, rvec, tvec, criteria)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.ravel()
    uv, _ = Camera(intrinsics, R, t).project(obj)
    return R, t, float(np.sqrt(np.mean(np.sum((uv - corners) ** 2, axis=1))))


def calibrate_rig(
    images: Mapping[str, np.ndarray],
    intrinsics: Mapping[str, Intrinsics],
    *,
    pattern: tuple[int, int],
    square_size: float,
    imager: str = "rgb",
) -> RigCalibration:
    """Extrinsics of several cameras that see one chessboard; the board frame is the world.

    Parameters
    ----------
    images : mapping of view name to image
        One image per view, ``(h, w)`` or ``(h, w, 3)``.
    intrinsics : mapping of view name to Intrinsics
        E.g. from :func:`calibrate_intrinsics` or a calibration file.
    pattern : (int, int)
        ``(cols, rows)`` inner corners; ``cols + rows`` must be odd so that every view orders
        the corners the same way.
    square_size : float
        Side of a square, metres.
    imager : str
        Name of the calibrated imager in each returned view.

    Returns
    -------
    RigCalibration
        World frame: the board's (module docstring), z up out of the board.

    Raises
    ------
    ChessboardNotFoundError
        Naming the view whose image has no board.
    KeyError
        If a view has no intrinsics.
    """
    cols, rows = _check_pattern(pattern)
    if (cols + rows) % 2 == 0:
        raise ValueError(
            f"pattern {pattern}: cols + rows is even, so the board looks the same after a half "
            "turn and views may disagree on its orientation; use e.g. 9x6 inner corners"
        )
    views, rms, found = {}, {}, {}
    for name, img in images.items():
        if name not in intrinsics:
            raise KeyError(f"view {name!r} has no intrinsics (have {list(intrinsics)})")
        intr = intrinsics[name]
        if np.shape(img)[:2] != (intr.height, intr.width):
            raise ValueError(
                f"view {name}: image is {np.shape(img)[1]}x{np.shape(img)[0]}, "
                f"intrinsics are for {intr.width}x{intr.height}"
            )
        c = find_chessboard_corners(img, (cols, rows), name=f"view {name}")
        R, t, e = board_pose(c, intr, pattern=(cols, rows), square_size=square_size)
        views[name] = View(name=name, intrinsics={imager: intr}, extrinsics={imager: (R, t)})
        rms[name] = e
        found[name] = c
    return RigCalibration(rig=Rig(views), rms=rms, corners=found)
