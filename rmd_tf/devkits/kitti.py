"""KITTI raw as distributed: folder layout, split files and Velodyne scans.

Layout under the raw root (calibration files: `rmd_tf.devkits.kitti_calibration`):

    <date>/calib_cam_to_cam.txt, <date>/calib_velo_to_cam.txt
    <date>/<drive>/image_02/data/<frame:010d>.png   left colour camera (.jpg if converted)
    <date>/<drive>/image_03/data/<frame:010d>.png   right colour camera
    <date>/<drive>/velodyne_points/data/<frame:010d>.bin   float32 (x, y, z, reflectance) per point

A split file lists one image per line, in either form:

    2011_09_26/2011_09_26_drive_0002_sync 0000000069 l          Monodepth2 (side l or r, optional)
    2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png [<right image path>]
                                                                Eigen / Monodepth v1 (first path used)

Side `r`, or a first path in image_03, selects the right camera (image_03).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import numpy as np

from rmd_tf.errors import FormatError
from rmd_tf.fileio import read_text_lines

LEFT_CAMERA, RIGHT_CAMERA = 2, 3
#: tried in this order when looking for an image (`find_image`).
IMAGE_SUFFIXES = (".png", ".jpg")
VELODYNE_FOLDER = "velodyne_points"
#: bytes of one Velodyne point: float32 x, y, z, reflectance.
POINT_BYTES = 16

_SIDES = {"l": LEFT_CAMERA, "r": RIGHT_CAMERA}
_DRIVE = re.compile(r"(?P<date>[^/\s]+)/(?P<drive>[^/\s]+)")
_IMAGE_PATH = re.compile(
    r"(?P<date>[^/\s]+)/(?P<drive>[^/\s]+)/image_0(?P<camera>[23])/data/(?P<frame>[0-9]+)\.(png|jpg)"
)
_FRAME = re.compile(r"[0-9]+")


# --------------------------------------------------------------------- layout
def image_folder(camera: int) -> str:
    """'image_0<camera>': the folder of colour camera 2 (left) or 3 (right) in a drive."""
    return f"image_0{camera}"


def frame_path(drive: str, folder: str, frame: int, suffix: str) -> str:
    """'<date>/<drive>/<folder>/data/<frame:010d><suffix>', relative to the raw root.

    Args:
        drive: '<date>/<drive>' (`SplitEntry.drive_path`).
        folder: `image_folder(camera)` or VELODYNE_FOLDER.
        frame: the frame index.
        suffix: '.png', '.jpg' or '.bin'.
    """
    return f"{drive}/{folder}/data/{frame:010d}{suffix}"


def stereo_frames(root: Path, image_ext: str) -> dict[str, list[int]]:
    """'<date>/<drive>' -> sorted indices of the frames with both a left and a right image.

    Args:
        root: the raw root (folders named by date).
        image_ext: the image suffix, e.g. '.png'.
    """
    drives = {}
    for left_dir in sorted(root.glob(f"*/*_sync/{image_folder(LEFT_CAMERA)}/data")):
        drive = left_dir.parent.parent
        right_dir = drive / image_folder(RIGHT_CAMERA) / "data"
        indices = sorted(int(p.stem) for p in left_dir.glob(f"*{image_ext}") if (right_dir / p.name).is_file())
        if indices:
            drives[f"{drive.parent.name}/{drive.name}"] = indices
    return drives


# ------------------------------------------------------------------ split file
@dataclasses.dataclass(frozen=True)
class SplitEntry:
    """One split line: the image of `camera` (2 left, 3 right) at `frame` of `<date>/<drive>`."""

    date: str
    drive: str
    frame: int
    camera: int

    @property
    def name(self) -> str:
        """'<drive>/image_0<camera>/<frame:010d>': the sample name, unique within a split."""
        return f"{self.drive}/{image_folder(self.camera)}/{self.frame:010d}"

    @property
    def drive_path(self) -> str:
        """'<date>/<drive>', relative to the raw root."""
        return f"{self.date}/{self.drive}"

    def folder(self, root: Path) -> Path:
        """The drive's folder under the raw root."""
        return root / self.date / self.drive


def parse_split_line(line: str, where: str) -> SplitEntry:
    """One split line of either form (see the module docstring).

    Args:
        line: a line that is not blank.
        where: prefixes the error message, e.g. 'file:line'.

    Raises:
        FormatError: for a line of neither form.
    """
    tokens = line.split()
    path = _IMAGE_PATH.fullmatch(tokens[0])
    if path and len(tokens) <= 2:
        return SplitEntry(path["date"], path["drive"], int(path["frame"]), int(path["camera"]))
    drive = _DRIVE.fullmatch(tokens[0])
    if (drive and len(tokens) in (2, 3) and _FRAME.fullmatch(tokens[1])
            and (len(tokens) == 2 or tokens[2] in _SIDES)):
        camera = _SIDES[tokens[2]] if len(tokens) == 3 else LEFT_CAMERA
        return SplitEntry(drive["date"], drive["drive"], int(tokens[1]), camera)
    raise FormatError(f"{where}: expected '<date>/<drive> <frame> [l|r]' or "
                      f"'<date>/<drive>/image_0[23]/data/<frame>.png|jpg [right path]', got {line.strip()!r}")


def read_split(path: str | os.PathLike, allow_repeats: bool = False) -> list[SplitEntry]:
    """The entries of a split file in line order (blank lines skipped).

    Args:
        path: the split file.
        allow_repeats: an image listed twice counts once (at its first line); when False it
            is an error.

    Raises:
        FormatError: naming the file (and line) when it is missing, not UTF-8, lists no image,
            has a line of neither form, or (unless `allow_repeats`) lists one image twice.
    """
    entries: dict[str, SplitEntry] = {}
    first_line: dict[str, int] = {}
    for number, line in enumerate(read_text_lines(path), start=1):
        if not line.strip():
            continue
        entry = parse_split_line(line, f"{path}:{number}")
        if entry.name in entries:
            if allow_repeats:
                continue
            raise FormatError(f"{path}:{number}: {entry.name} already listed on line {first_line[entry.name]}")
        entries[entry.name] = entry
        first_line[entry.name] = number
    if not entries:
        raise FormatError(f"{path}: the split file lists no images")
    return list(entries.values())


def frames_by_drive(entries: list[SplitEntry]) -> dict[str, list[int]]:
    """'<date>/<drive>' -> sorted frame indices listed for either camera (drives in split order)."""
    frames: dict[str, set[int]] = {}
    for entry in entries:
        frames.setdefault(entry.drive_path, set()).add(entry.frame)
    return {drive: sorted(indices) for drive, indices in frames.items()}


# --------------------------------------------------------------------- files
def find_image(root: Path, entry: SplitEntry) -> Path:
    """The image file of a split entry: the first of IMAGE_SUFFIXES that exists.

    Raises:
        FormatError: naming the .png path when neither file exists.
    """
    candidates = [root / frame_path(entry.drive_path, image_folder(entry.camera), entry.frame, suffix)
                  for suffix in IMAGE_SUFFIXES]
    for path in candidates:
        if path.is_file():
            return path
    raise FormatError(f"{candidates[0]}: missing (image; {candidates[1].name} not found either)")


def velodyne_scan_path(root: Path, entry: SplitEntry) -> Path:
    """The Velodyne scan of the entry's frame (the same for both cameras)."""
    return root / frame_path(entry.drive_path, VELODYNE_FOLDER, entry.frame, ".bin")


def read_velodyne_points(path: str | os.PathLike) -> np.ndarray:
    """float32 [N, 4] (x forward, y left, z up, reflectance) of one little-endian .bin scan.

    Raises:
        FormatError: naming the file when it cannot be read or is not whole 16-byte points.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise FormatError(f"{path}: cannot read the Velodyne scan ({error.strerror})") from error
    if len(data) % POINT_BYTES:
        raise FormatError(f"{path}: {len(data)} bytes is not a whole number of {POINT_BYTES}-byte points "
                          "(float32 x, y, z, reflectance); truncated?")
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)
