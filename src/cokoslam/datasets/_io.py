"""File helpers shared by the loaders: folder checks, image listing and reading, intrinsics files.

Every failure is a `DatasetError` whose one-line message starts with the offending path, because the
CLI prints exactly that line to the user.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cokoslam.errors import DatasetError
from cokoslam.types import Intrinsics

RGB_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm")
DEPTH_EXTENSIONS = (".png", ".pgm", ".tif", ".tiff")

_LAST_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def require_dir(path: Path, what: str) -> Path:
    if not path.exists():
        raise DatasetError(f"{path}: {what} not found")
    if not path.is_dir():
        raise DatasetError(f"{path}: {what} is not a folder")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.exists():
        raise DatasetError(f"{path}: {what} not found")
    if not path.is_file():
        raise DatasetError(f"{path}: {what} is not a file")
    return path


def first_existing_dir(root: Path, names: tuple[str, ...], what: str) -> Path:
    """The first of root/<name> that is a folder (e.g. rgb/ or color/), else a DatasetError naming all tried."""
    for name in names:
        if (root / name).is_dir():
            return root / name
    tried = ", ".join(f"{n}/" for n in names)
    raise DatasetError(f"{root}: no {what} folder (looked for {tried})")


def numeric_key(path: Path) -> tuple:
    """Sort key that orders frame2 before frame10: (text before the last number, the number, name)."""
    match = _LAST_NUMBER.search(path.stem)
    if match is None:
        return (path.stem, -1, path.name)
    return (path.stem[: match.start()], int(match.group(1)), path.name)


def list_images(folder: Path, extensions: tuple[str, ...], what: str, prefix: str = "") -> list[Path]:
    """Non-hidden files of `folder` whose name starts with `prefix` and ends with one of `extensions`,
    sorted numerically. An empty result is a DatasetError."""
    require_dir(folder, f"{what} folder")
    files = [
        p
        for p in folder.iterdir()
        if p.is_file()
        and not p.name.startswith(".")
        and p.name.startswith(prefix)
        and p.suffix.lower() in extensions
    ]
    if not files:
        patterns = ", ".join(f"{prefix}*{e}" for e in extensions)
        raise DatasetError(f"{folder}: no {what} images ({patterns})")
    return sorted(files, key=numeric_key)


def _read_bytes(path: Path, what: str) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} image not found") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read {what} image ({exc.strerror})") from None
    # libjpeg decodes a truncated JPEG into a partly grey image with only a stderr warning, so
    # check the end-of-image marker ourselves (PNG truncation already makes imdecode fail).
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-64:]:
        raise DatasetError(f"{path}: truncated JPEG (no end-of-image marker)")
    return np.frombuffer(data, dtype=np.uint8)


def read_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 in RGB order."""
    image = cv2.imdecode(_read_bytes(path, "rgb"), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: unreadable rgb image (truncated or not an image?)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: Path) -> np.ndarray:
    """[H, W] uint16 as stored on disk; anything else (8-bit, colour, float) is a DatasetError."""
    image = cv2.imdecode(_read_bytes(path, "depth"), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: unreadable depth image (truncated or not an image?)")
    if image.ndim != 2:
        raise DatasetError(f"{path}: depth image has {image.shape[2]} channels, expected a single-channel uint16 image")
    if image.dtype != np.uint16:
        raise DatasetError(f"{path}: depth image is {image.dtype}, expected uint16 (16-bit PNG/PGM)")
    return image


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an rgb image (reads it)."""
    height, width = read_rgb(path).shape[:2]
    return width, height


# --------------------------------------------------------------------------------------------------
# Intrinsics files


@dataclass(frozen=True)
class CameraFile:
    """What an intrinsics file says; width/height/depth_scale are None when the file does not say."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None
    depth_scale: float | None = None


def make_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int, height: int, source: Path) -> Intrinsics:
    """Intrinsics, with Intrinsics' own ValueError turned into a DatasetError naming `source`."""
    try:
        return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
    except (TypeError, ValueError):
        raise DatasetError(
            f"{source}: bad intrinsics fx={fx} fy={fy} cx={cx} cy={cy} size={width}x{height} "
            "(focal lengths must be positive and finite)"
        ) from None


def _number(value: object, key: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetError(f"{path}: '{key}' must be a number, got {value!r}")
    return float(value)


def read_intrinsics_json(path: Path) -> CameraFile:
    """Flat `{"fx", "fy", "cx", "cy"[, "width", "height", "depth_scale"]}` or Open3D's
    PinholeCameraIntrinsic `{"width", "height", "intrinsic_matrix": [9 values, column-major]}`."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read intrinsics ({exc})") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object with intrinsics")

    if "intrinsic_matrix" in data:
        values = data["intrinsic_matrix"]
        if not isinstance(values, list) or len(values) != 9:
            raise DatasetError(f"{path}: 'intrinsic_matrix' must be a list of 9 numbers")
        K = np.array([_number(v, "intrinsic_matrix", path) for v in values]).reshape(3, 3).T  # column-major
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise DatasetError(f"{path}: missing intrinsics keys {missing} (need fx, fy, cx, cy or intrinsic_matrix)")
        fx, fy, cx, cy = (_number(data[k], k, path) for k in ("fx", "fy", "cx", "cy"))

    def optional(key: str) -> float | None:
        return _number(data[key], key, path) if key in data else None

    width, height, scale = optional("width"), optional("height"), optional("depth_scale")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise DatasetError(f"{path}: depth_scale must be positive, got {scale}")
    return CameraFile(
        fx, fy, cx, cy,
        None if width is None else int(width),
        None if height is None else int(height),
        scale,
    )


def read_intrinsics_txt(path: Path) -> CameraFile:
    """Whitespace- or comma-separated numbers (# comments allowed): `fx fy cx cy` or a row-major 3x3 K."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read intrinsics ({exc})") from None
    tokens = " ".join(line.split("#", 1)[0] for line in text.splitlines()).replace(",", " ").split()
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise DatasetError(f"{path}: intrinsics must be numbers (fx fy cx cy, or a 3x3 matrix)") from None
    if len(values) == 4:
        return CameraFile(*values)
    if len(values) == 9:
        K = np.array(values).reshape(3, 3)
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
            raise DatasetError(f"{path}: not a pinhole matrix (last row must be 0 0 1)")
        return CameraFile(K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    raise DatasetError(f"{path}: expected 4 numbers (fx fy cx cy) or 9 (3x3 matrix), got {len(values)}")


def find_intrinsics_file(folder: Path) -> Path | None:
    for name in ("intrinsics.json", "intrinsics.txt"):
        if (folder / name).is_file():
            return folder / name
    return None


def read_intrinsics_file(path: Path) -> CameraFile:
    return read_intrinsics_json(path) if path.suffix == ".json" else read_intrinsics_txt(path)


def resolve_camera(
    folder: Path,
    first_rgb: Path,
    *,
    fx: float | None,
    fy: float | None,
    cx: float | None,
    cy: float | None,
    what: str,
) -> tuple[Intrinsics, float | None]:
    """Intrinsics from keyword arguments (all four) or else the folder's intrinsics file, sized from the
    first rgb image. Returns (intrinsics, depth_scale from the file or None)."""
    given = [v is not None for v in (fx, fy, cx, cy)]
    width, height = image_size(first_rgb)
    if all(given):
        return make_intrinsics(fx, fy, cx, cy, width, height, folder), None
    if any(given):
        raise ValueError("give all of fx, fy, cx, cy or none of them")
    path = find_intrinsics_file(folder)
    if path is None:
        raise DatasetError(
            f"{folder}: no intrinsics for this {what} (add intrinsics.json with fx, fy, cx, cy, "
            "or intrinsics.txt, or pass fx=, fy=, cx=, cy=)"
        )
    cam = read_intrinsics_file(path)
    if (cam.width is not None and cam.width != width) or (cam.height is not None and cam.height != height):
        raise DatasetError(f"{path}: intrinsics are for {cam.width}x{cam.height} but {first_rgb} is {width}x{height}")
    return make_intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, width, height, path), cam.depth_scale


def image_pairs(rgb_dir: Path, depth_dir: Path, depth_extensions: tuple[str, ...]) -> tuple[list[Path], list[Path]]:
    """rgb and depth images of two folders, each sorted numerically and paired by position."""
    rgb_paths = list_images(rgb_dir, RGB_EXTENSIONS, "rgb")
    depth_paths = list_images(depth_dir, depth_extensions, "depth")
    if len(rgb_paths) != len(depth_paths):
        raise DatasetError(f"{depth_dir}: {len(depth_paths)} depth images but {rgb_dir} has {len(rgb_paths)} rgb images")
    return rgb_paths, depth_paths


def resolve_depth_scale(given: float | None, from_file: float | None, default: float) -> float:
    """The keyword argument wins, then the intrinsics file, then the loader's default."""
    scale = given if given is not None else from_file if from_file is not None else default
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"depth_scale must be positive, got {scale}")
    return float(scale)
