"""DeepLabCut keypoints and camera calibrations -> a `Sequence` (host side, NumPy/OpenCV).

DeepLabCut (DLC) writes, per analysed video, a table with one row per frame and, per
body part, the columns ``x``, ``y`` (pixels) and ``likelihood``:

* CSV: three header rows (``scorer``, ``bodyparts``, ``coords``; multi-animal DLC adds
  an ``individuals`` row after ``scorer``), whose first cell is the level name, then
  one row per frame whose first cell is the frame index.  Missing values are empty
  cells.
* HDF5 (``.h5``): a pandas DataFrame with the same MultiIndex columns, written with
  ``df.to_hdf(path, key="df_with_missing", format="table", mode="w")``.  Reading it
  needs pandas and PyTables (``pip install "jaxneedle[dlc]"``).

Typical use, one DLC file per camera of a calibrated stereo rig::

    seq = sequence_from_dlc(
        ["left.csv", "right.csv"], "stereo.yaml", radius_m=0.0045, arc_rad=3 * np.pi / 4
    )
    jaxneedle.contract.save_sequence("needle.npz", seq)
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
from collections.abc import Sequence as SequenceABC
from typing import NamedTuple

import cv2
import numpy as np

from jaxneedle.contract import (
    ContractError,
    Sequence,
    _check_extrinsics,
    _read_npz,
    validate_sequence,
)

__all__ = [
    "CameraCalibration",
    "DlcTable",
    "load_calibration",
    "read_actions",
    "read_calibration",
    "read_dlc",
    "sequence_from_dlc",
]

_log = logging.getLogger(__name__)

_COORDS = ("x", "y", "likelihood")
_INSTALL_HINT = (
    'reading DeepLabCut .h5 files needs pandas and PyTables: pip install "jaxneedle[dlc]"'
)


class DlcTable(NamedTuple):
    """One DeepLabCut output table (one camera / video).

    T frames, P body parts, in the file's column order.
    """

    scorer: str  # the DLC network name (first header row)
    bodyparts: tuple[str, ...]  # (P,) body-part names
    xy: np.ndarray  # (T, P, 2) float64 px, NaN where DLC wrote no value
    likelihood: np.ndarray  # (T, P) float64 in [0, 1], NaN where missing


class CameraCalibration(NamedTuple):
    """A calibrated rig of C cameras (pinhole + optional OpenCV distortion)."""

    intrinsics: np.ndarray  # (C, 3, 3) float64, K per camera
    extrinsics: np.ndarray  # (C, 4, 4) float64, x_cam = T @ x_ref (metres)
    image_size: np.ndarray  # (C, 2) int64, (width, height) px
    distortion: np.ndarray  # (C, 14) float64 OpenCV coefficients, zero-padded


# ----------------------------------------------------------------------------------------
# DeepLabCut tables
# ----------------------------------------------------------------------------------------


def read_dlc(path: str | os.PathLike, *, individual: str | None = None) -> DlcTable:
    """Read a DeepLabCut ``.csv`` or ``.h5`` keypoint file.

    Args:
      path: DLC output file; ``.h5`` / ``.hdf5`` are read with pandas, anything else
        as CSV (no pandas needed).
      individual: for multi-animal files (an ``individuals`` header level), the
        individual to keep.  Required when the file holds more than one individual;
        a file with a single individual is flattened without it.

    Returns:
      A `DlcTable`; body parts in file order.

    Raises:
      ValueError: the file is not a DLC table (naming the file and the problem:
        header rows, missing ``x`` / ``y`` / ``likelihood`` columns, non-numeric
        values, several scorers, ambiguous individuals).
      FileNotFoundError: ``path`` does not exist.
      ImportError: an ``.h5`` file and pandas / PyTables are not installed.

    Example:
      >>> table = read_dlc("cam0DLC_resnet50.csv")  # doctest: +SKIP
      >>> table.xy.shape, table.bodyparts  # doctest: +SKIP
      ((250, 5, 2), ('tail', 'b1', 'b2', 'b3', 'tip'))
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a folder, expected a DeepLabCut .csv or .h5 file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such DeepLabCut file")
    if path.lower().endswith((".h5", ".hdf5", ".hdf")):
        level_names, columns, values = _read_dlc_h5(path)
    else:
        level_names, columns, values = _read_dlc_csv(path)
    return _table_from_columns(path, level_names, columns, values, individual)


def _read_dlc_csv(path: str) -> tuple[list[str], list[tuple[str, ...]], np.ndarray]:
    rows = _csv_rows(path, "a DeepLabCut CSV")
    if not rows:
        raise ValueError(f"{path}: empty file, expected a DeepLabCut CSV")
    # Header rows: first cell is the level name, until the "coords" row.
    num_header = None
    for i, row in enumerate(rows[:6]):
        if row and row[0].strip().lower() == "coords":
            num_header = i + 1
            break
    if num_header is None:
        first = [r[0] if r else "" for r in rows[:4]]
        raise ValueError(
            f"{path}: expected DeepLabCut header rows 'scorer', 'bodyparts', 'coords' "
            f"(first column), got {first}"
        )
    header = rows[:num_header]
    level_names = [r[0].strip().lower() for r in header]
    width = len(header[-1])
    if any(len(r) != width for r in header):
        raise ValueError(f"{path}: header rows have different lengths {[len(r) for r in header]}")
    # Extra index columns (e.g. labeled-data files indexed by folder / video / image):
    # columns left of the data whose header cells are all empty.
    first_data = 1
    while first_data < width and all(not r[first_data].strip() for r in header):
        first_data += 1
    columns = [tuple(r[j].strip() for r in header) for j in range(first_data, width)]
    body = rows[num_header:]
    # pandas writes an index-name row ("frame,,,...") when the index is named.
    if body and body[0] and not _is_number(body[0][0]) and all(not c.strip() for c in body[0][1:]):
        body = body[1:]
    body = [r for r in body if any(c.strip() for c in r)]  # trailing blank lines
    values = np.empty((len(body), len(columns)), dtype=np.float64)
    for i, row in enumerate(body):
        if len(row) != width:
            raise ValueError(
                f"{path}: line {num_header + i + 1}: expected {width} cells, got {len(row)}"
            )
        for j in range(first_data, width):
            cell = row[j].strip()
            if not cell:
                values[i, j - first_data] = np.nan
                continue
            try:
                values[i, j - first_data] = float(cell)
            except ValueError:
                name = "/".join(columns[j - first_data][1:])
                raise ValueError(
                    f"{path}: line {num_header + i + 1}, column {j + 1} ({name}): "
                    f"expected a number, got {cell!r}"
                ) from None
    return level_names, columns, values


def _csv_rows(path: str, what: str) -> list[list[str]]:
    """The rows of a UTF-8 CSV file; a binary or undecodable file names ``path``."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            return list(csv.reader(handle))
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: expected {what} (UTF-8 text): {err}") from None


def _read_dlc_h5(path: str) -> tuple[list[str], list[tuple[str, ...]], np.ndarray]:
    try:
        import pandas as pd
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(f"{path}: {_INSTALL_HINT}") from err
    try:
        try:
            frame = pd.read_hdf(path)
        except ValueError:  # several keys in the file: DLC's key
            frame = pd.read_hdf(path, key="df_with_missing")
    except ImportError as err:  # pragma: no cover - PyTables missing
        raise ImportError(f"{path}: {_INSTALL_HINT}") from err
    except KeyError as err:
        raise ValueError(f"{path}: no DeepLabCut table (key 'df_with_missing'): {err}") from None
    except (OSError, RuntimeError) as err:  # not HDF5, truncated (tables.HDF5ExtError)
        raise ValueError(
            f"{path}: cannot read it as HDF5, expected a DeepLabCut .h5 file ({_hdf5_reason(err)})"
        ) from None
    if not isinstance(frame, pd.DataFrame) or not isinstance(frame.columns, pd.MultiIndex):
        raise ValueError(
            f"{path}: expected a DataFrame with MultiIndex columns (scorer, bodyparts, coords)"
        )
    level_names = [str(n).strip().lower() for n in frame.columns.names]
    columns = [tuple(str(v).strip() for v in col) for col in frame.columns]
    try:
        values = frame.to_numpy(dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: expected numeric x / y / likelihood values: {err}") from None
    return level_names, columns, values


def _hdf5_reason(err: Exception) -> str:
    """The innermost line of an HDF5 error back trace ("file signature not found")."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if "End of HDF5 error back trace" in lines[1:]:
        return lines[lines.index("End of HDF5 error back trace") - 1]
    return lines[-1] if lines else type(err).__name__


def _table_from_columns(
    path: str,
    level_names: list[str],
    columns: list[tuple[str, ...]],
    values: np.ndarray,
    individual: str | None,
) -> DlcTable:
    for required in ("scorer", "bodyparts", "coords"):
        if required not in level_names:
            raise ValueError(
                f"{path}: expected header levels scorer / [individuals /] bodyparts / coords, "
                f"got {level_names}"
            )
    i_scorer = level_names.index("scorer")
    i_part = level_names.index("bodyparts")
    i_coord = level_names.index("coords")
    i_ind = level_names.index("individuals") if "individuals" in level_names else None
    if not columns:
        raise ValueError(f"{path}: no body-part columns")

    scorers = list(dict.fromkeys(c[i_scorer] for c in columns))
    if len(scorers) != 1:
        raise ValueError(f"{path}: expected one scorer, got {scorers}")

    keep = np.ones(len(columns), dtype=bool)
    if i_ind is not None:
        individuals = list(dict.fromkeys(c[i_ind] for c in columns))
        if individual is None:
            if len(individuals) > 1:
                raise ValueError(
                    f"{path}: multi-animal file with individuals {individuals}; "
                    "pass individual=<name> (CLI: --individual NAME) to pick one"
                )
        elif individual not in individuals:
            raise ValueError(f"{path}: individual {individual!r} not in file, got {individuals}")
        else:
            keep = np.array([c[i_ind] == individual for c in columns])
    elif individual is not None:
        raise ValueError(
            f"{path}: individual={individual!r} given but the file has no 'individuals' level"
        )

    parts: dict[str, dict[str, int]] = {}
    for j, col in enumerate(columns):
        if not keep[j]:
            continue
        coord = col[i_coord].lower()
        slot = parts.setdefault(col[i_part], {})
        if coord in slot:
            raise ValueError(f"{path}: duplicate column {col[i_part]}/{coord}")
        slot[coord] = j
    for name, slot in parts.items():
        missing = [c for c in _COORDS if c not in slot]
        if missing:
            raise ValueError(
                f"{path}: body part {name!r}: missing column(s) {missing}, "
                f"expected x, y, likelihood, got {sorted(slot)}"
            )
    names = tuple(parts)
    num_frames = values.shape[0]
    xy = np.empty((num_frames, len(names), 2), dtype=np.float64)
    likelihood = np.empty((num_frames, len(names)), dtype=np.float64)
    for p, name in enumerate(names):
        xy[:, p, 0] = values[:, parts[name]["x"]]
        xy[:, p, 1] = values[:, parts[name]["y"]]
        likelihood[:, p] = values[:, parts[name]["likelihood"]]
    if np.any(np.isinf(xy)) or np.any(np.isinf(likelihood)):
        raise ValueError(f"{path}: infinite x / y / likelihood values")
    # A likelihood outside [0, 1] is not a DeepLabCut confidence (a shifted column?).
    bad = np.argwhere(~((likelihood >= 0.0) & (likelihood <= 1.0)) & ~np.isnan(likelihood))
    if bad.size:
        t, p = bad[0]
        raise ValueError(
            f"{path}: body part {names[p]!r}, frame {t}: likelihood {likelihood[t, p]:g} "
            f"is outside [0, 1] ({len(bad)} such values)"
        )
    return DlcTable(scorers[0], names, xy, likelihood)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# ----------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------


def read_calibration(
    path: str | os.PathLike,
    *,
    image_size: tuple[int, int] | None = None,
    unit_m: float = 1.0,
) -> CameraCalibration:
    """Read a camera calibration (intrinsics, extrinsics, image size, distortion).

    Accepted formats (chosen by the file extension):

    * OpenCV ``.yaml`` / ``.yml`` / ``.xml`` (read with ``cv2.FileStorage``):

      - stereo: camera matrices ``K1`` / ``K2`` (or ``M1`` / ``M2``,
        ``cameraMatrix1`` / ``cameraMatrix2``), optional distortion ``D1`` / ``D2``
        (or ``distCoeffs1`` / ``distCoeffs2``), and ``R`` (3x3, or a 3-vector
        Rodrigues), ``T`` (3): camera 1 relative to camera 0, ``x_1 = R x_0 + T``,
        as written by ``cv2.stereoCalibrate``.  Camera 0 is the reference frame.
      - mono: ``camera_matrix`` (or ``K``, ``cameraMatrix``), optional distortion
        ``distortion_coefficients`` (or ``D``, ``dist_coeffs``, ``distCoeffs``);
        the camera is the reference frame.
      - image size: ``image_width`` and ``image_height``, or ``image_size``
        ``[width, height]``.

    * ``.json``: ``{"cameras": [{"K": 3x3, "T_cam_ref": 4x4 (optional, identity),
      "image_size": [w, h], "dist": [k1, k2, p1, p2, ...] (optional)}, ...]}``;
      ``distortion`` is accepted for ``dist``.
    * ``.npz``: ``intrinsics`` (C, 3, 3), ``extrinsics`` (C, 4, 4), and optionally
      ``image_size`` (C, 2) and ``distortion`` (C, k).

    Args:
      path: calibration file.
      image_size: ``(width, height)`` px for files that do not store it (all cameras).
        For a file that stores it, it must agree (a mismatch is an error).
      unit_m: metres per length unit of the file's translations (``1e-3`` when ``T``
        is in millimetres, as with a checkerboard measured in mm).

    Returns:
      A `CameraCalibration`; ``distortion`` zero-padded to OpenCV's 14 coefficients.

    Raises:
      ValueError: unknown format, missing keys, or invalid matrices (naming the file
        and the key).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such calibration file")
    if not (math.isfinite(unit_m) and unit_m > 0):
        raise ValueError(f"unit_m: expected a positive finite number, got {unit_m}")
    ext = os.path.splitext(path)[1].lower()
    if ext in (".yaml", ".yml", ".xml"):
        ks, ts, sizes, dists = _calibration_opencv(path)
    elif ext == ".json":
        ks, ts, sizes, dists = _calibration_json(path)
    elif ext == ".npz":
        ks, ts, sizes, dists = _calibration_npz(path)
    else:
        raise ValueError(
            f"{path}: unknown calibration format {ext!r}, expected .yaml/.yml/.xml, .json or .npz"
        )
    num_cameras = len(ks)
    if num_cameras == 0:
        raise ValueError(f"{path}: no cameras")
    intrinsics = np.stack([_check_k(path, f"camera {c}: K", k) for c, k in enumerate(ks)])
    extrinsics = np.stack([_check_t(path, f"camera {c}: extrinsics", t) for c, t in enumerate(ts)])
    extrinsics[:, :3, 3] *= unit_m
    size_rows = []
    given = None if image_size is None else _check_size(path, "image_size argument", image_size)
    for c, size in enumerate(sizes):
        if size is None:
            if given is None:
                raise ValueError(
                    f"{path}: camera {c}: no image size (expected image_width/image_height "
                    "or image_size); pass image_size=(width, height) (CLI: --image-size W H)"
                )
            size = given
        row = _check_size(path, f"camera {c}: image_size", size)
        if given is not None and not np.array_equal(row, given):
            raise ValueError(
                f"{path}: camera {c}: the file's image size {row.tolist()} differs from the "
                f"given image_size {given.tolist()} (CLI: --image-size); drop one of them"
            )
        size_rows.append(row)
    distortion = np.zeros((num_cameras, 14), dtype=np.float64)
    for c, dist in enumerate(dists):
        if dist is None:
            continue
        d = np.asarray(dist, dtype=np.float64).ravel()
        if d.size not in (0, 4, 5, 8, 12, 14):
            raise ValueError(
                f"{path}: camera {c}: distortion: expected 4, 5, 8, 12 or 14 coefficients, "
                f"got {d.size}"
            )
        if not np.all(np.isfinite(d)):
            raise ValueError(
                f"{path}: camera {c}: distortion: expected finite coefficients, got {d.tolist()}"
            )
        distortion[c, : d.size] = d
    return CameraCalibration(intrinsics, extrinsics, np.stack(size_rows), distortion)


def load_calibration(
    path: str | os.PathLike,
    *,
    image_size: tuple[int, int] | None = None,
    unit_m: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a calibration as ``(intrinsics (C,3,3), extrinsics (C,4,4), image_size (C,2))``.

    The accepted files and keys are those of `read_calibration` (OpenCV YAML/XML with
    ``K1``/``K2`` or ``M1``/``M2``, ``R``, ``T``, or mono ``camera_matrix``/``K``;
    JSON ``{"cameras": [{"K", "T_cam_ref", "image_size"}]}``; npz ``intrinsics``,
    ``extrinsics``, ``image_size``).  Use `read_calibration` for the distortion
    coefficients as well.
    """
    cal = read_calibration(path, image_size=image_size, unit_m=unit_m)
    return cal.intrinsics, cal.extrinsics, cal.image_size


def _calibration_opencv(path: str):
    try:
        return _read_opencv_storage(path)
    except (cv2.error, SystemError) as err:  # a parse error (SystemError wraps cv2.error)
        raise ValueError(
            f"{path}: not a valid OpenCV YAML/XML calibration ({_cv2_reason(err)})"
        ) from None


def _cv2_reason(err: Exception) -> str:
    """What an OpenCV parse error says, e.g. "calib.yaml(2): Missing , between the elements"."""
    cause = err.__cause__ if isinstance(err.__cause__, cv2.error) else err
    text = " ".join(str(cause).split())
    match = re.search(r"in function '(.*)'$", text)
    return match.group(1) if match else text


def _read_opencv_storage(path: str):
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ValueError(f"{path}: cv2.FileStorage could not open the file")
    try:

        def node(*names):
            for name in names:
                n = fs.getNode(name)
                if not n.empty() and not n.isNone():
                    return name, n
            return None, None

        def array(n):
            if n.isSeq():
                return np.array([n.at(i).real() for i in range(n.size())], dtype=np.float64)
            if n.isReal() or n.isInt():
                return np.array([n.real()], dtype=np.float64)
            m = n.mat()
            if m is None:
                raise ValueError(f"{path}: node {n.name()!r}: expected a matrix")
            return np.asarray(m, dtype=np.float64)

        size = None
        _, w = node("image_width", "imageWidth")
        _, h = node("image_height", "imageHeight")
        if w is not None and h is not None:
            size = (w.real(), h.real())
        else:
            _, s = node("image_size", "imageSize")
            if s is not None:
                size = array(s).ravel()

        _, k0 = node("K1", "M1", "cameraMatrix1", "camera_matrix_1")
        if k0 is not None:
            name1, k1 = node("K2", "M2", "cameraMatrix2", "camera_matrix_2")
            if k1 is None:
                raise ValueError(f"{path}: stereo calibration has K1/M1 but no K2/M2")
            _, r = node("R")
            _, t = node("T")
            if r is None or t is None:
                raise ValueError(f"{path}: stereo calibration: missing 'R' and/or 'T'")
            rot = array(r)
            if rot.size == 3:
                rot = cv2.Rodrigues(rot.reshape(3, 1))[0]
            elif rot.size != 9:
                raise ValueError(f"{path}: R: expected 3x3 or a 3-vector, got {rot.shape}")
            trans = array(t).ravel()
            if trans.size != 3:
                raise ValueError(f"{path}: T: expected 3 values, got {trans.size}")
            t1 = np.eye(4)
            t1[:3, :3] = rot.reshape(3, 3)
            t1[:3, 3] = trans
            _, d0 = node("D1", "distCoeffs1", "dist_coeffs_1")
            _, d1 = node("D2", "distCoeffs2", "dist_coeffs_2")
            dists = [None if d is None else array(d) for d in (d0, d1)]
            return [array(k0), array(k1)], [np.eye(4), t1], [size, size], dists
        _, k = node("camera_matrix", "K", "cameraMatrix", "M")
        if k is None:
            raise ValueError(
                f"{path}: expected stereo keys K1/K2 (or M1/M2) with R, T, or a mono "
                "'camera_matrix' / 'K'"
            )
        _, d = node("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")
        return [array(k)], [np.eye(4)], [size], [None if d is None else array(d)]
    finally:
        fs.release()


def _calibration_json(path: str):
    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: invalid JSON: {err}") from None
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise ValueError(f'{path}: expected {{"cameras": [{{"K": ..., ...}}, ...]}}')
    ks, ts, sizes, dists = [], [], [], []
    for c, cam in enumerate(data["cameras"]):
        if not isinstance(cam, dict) or "K" not in cam:
            raise ValueError(f"{path}: cameras[{c}]: expected an object with key 'K'")
        ks.append(_as_float(path, f"cameras[{c}].K", cam["K"]))
        ts.append(_as_float(path, f"cameras[{c}].T_cam_ref", cam.get("T_cam_ref", np.eye(4))))
        sizes.append(cam.get("image_size"))
        dist = cam.get("dist", cam.get("distortion"))
        dists.append(None if dist is None else _as_float(path, f"cameras[{c}].dist", dist))
    return ks, ts, sizes, dists


_NPZ_CALIBRATION_KEYS = ("intrinsics", "extrinsics", "image_size", "distortion")


def _calibration_npz(path: str):
    try:
        data = _read_npz(path, _NPZ_CALIBRATION_KEYS)
    except ContractError as err:  # not an archive, corrupt, or an object (pickled) member
        key, _, problem = str(err).partition(": ")
        if key == "path":
            raise ValueError(f"calibration {problem}") from None  # problem names the file
        raise ValueError(f"{path}: {key}: expected a numeric array; {problem}") from None
    missing = [k for k in _NPZ_CALIBRATION_KEYS[:2] if k not in data]
    if missing:
        raise ValueError(
            f"{path}: missing key(s) {missing}, expected intrinsics (C,3,3), extrinsics (C,4,4), "
            "and optionally image_size (C,2) and distortion (C,k)"
        )
    ks = _as_float(path, "intrinsics", data["intrinsics"])
    ts = _as_float(path, "extrinsics", data["extrinsics"])
    stored = "image_size" in data
    sizes = _as_float(path, "image_size", data["image_size"]) if stored else np.zeros((len(ks), 2))
    dist = _as_float(path, "distortion", data["distortion"]) if "distortion" in data else None
    if ks.ndim != 3 or ts.ndim != 3 or sizes.ndim != 2:
        raise ValueError(
            f"{path}: expected intrinsics (C,3,3), extrinsics (C,4,4), image_size (C,2), got "
            f"{ks.shape}, {ts.shape}, {sizes.shape}"
        )
    num_cameras = ks.shape[0]
    if not (num_cameras == ts.shape[0] == sizes.shape[0]):
        raise ValueError(
            f"{path}: camera counts differ: intrinsics {num_cameras}, extrinsics "
            f"{ts.shape[0]}, image_size {sizes.shape[0]}"
        )
    if dist is None:
        dists = [None] * num_cameras
    elif not (dist.ndim == 1 and num_cameras == 1) and (dist.ndim < 2 or len(dist) != num_cameras):
        raise ValueError(
            f"{path}: distortion: expected (C, k) coefficients, one row per camera "
            f"(C = {num_cameras}), got shape {dist.shape}"
        )
    else:
        dists = list(dist.reshape(num_cameras, -1))
    return list(ks), list(ts), list(sizes) if stored else [None] * num_cameras, dists


def _as_float(path: str, name: str, value) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {name}: expected numbers, got {value!r}") from None


def _check_k(path: str, name: str, k) -> np.ndarray:
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"{path}: {name}: expected a 3x3 matrix, got shape {k.shape}")
    if not np.all(np.isfinite(k)):
        raise ValueError(f"{path}: {name}: expected finite entries, got {k.tolist()}")
    if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[0, 0] <= 0 or k[1, 1] <= 0 or k[1, 0] != 0:
        raise ValueError(
            f"{path}: {name}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
            f"got {k.tolist()}"
        )
    return k


def _check_t(path: str, name: str, t) -> np.ndarray:
    """A 4x4 (or 3x4) rigid transform, checked as the sequence contract checks
    ``extrinsics`` (same tolerances), so that a calibration that passes here also
    passes when its sequence is validated."""
    t = np.array(t, dtype=np.float64)
    if t.shape == (3, 4):
        t = np.vstack([t, [0.0, 0.0, 0.0, 1.0]])
    if t.shape != (4, 4):
        raise ValueError(f"{path}: {name}: expected a 4x4 matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{path}: {name}: expected finite entries, got {t.tolist()}")
    try:
        _check_extrinsics(t[None])
    except ContractError as err:
        problem = str(err).partition("camera 0: ")[2]
        raise ValueError(f"{path}: {name}: {problem}") from None
    return t


def _check_size(path: str, name: str, size) -> np.ndarray:
    try:
        s = np.asarray(size, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        s = np.empty(0)
    if s.size != 2 or not np.all(np.isfinite(s)) or np.any(s < 1) or np.any(s != np.round(s)):
        raise ValueError(
            f"{path}: {name}: expected [width, height] positive integers, "
            f"got {np.asarray(size).tolist()!r}"
        )
    return s.astype(np.int64)


# ----------------------------------------------------------------------------------------
# Sequence assembly
# ----------------------------------------------------------------------------------------


def read_actions(path: str | os.PathLike, num_frames: int | None = None) -> np.ndarray:
    """Read a CSV of per-frame actions ``[db (m), dq (axis-angle rad)]``.

    Args:
      path: CSV file with T rows of 6 comma-separated numbers; an optional first
        header row (non-numeric) is skipped; blank lines are ignored.
      num_frames: when given, the expected T.

    Returns:
      ``(T, 6)`` float64.

    Raises:
      ValueError: wrong number of columns or rows, or non-numeric / non-finite values.
    """
    path = os.fspath(path)
    rows = [r for r in _csv_rows(path, "a CSV of actions") if any(c.strip() for c in r)]
    if rows and not all(_is_number(c) for c in rows[0]):
        rows = rows[1:]
    out = np.empty((len(rows), 6), dtype=np.float64)
    for i, row in enumerate(rows):
        if len(row) != 6:
            raise ValueError(f"{path}: row {i + 1}: expected 6 numbers, got {len(row)}")
        for j, cell in enumerate(row):
            try:
                out[i, j] = float(cell)
            except ValueError:
                raise ValueError(
                    f"{path}: row {i + 1}, column {j + 1}: expected a number, got {cell!r}"
                ) from None
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{path}: expected finite actions")
    if num_frames is not None and out.shape[0] != num_frames:
        raise ValueError(f"{path}: expected {num_frames} action rows, got {out.shape[0]}")
    return out


def sequence_from_dlc(
    camera_files: SequenceABC[str | os.PathLike],
    calibration: str | os.PathLike,
    radius_m: float,
    arc_rad: float,
    actions: str | os.PathLike | None = None,
    likelihood_threshold: float = 0.6,
    tail: str = "tail",
    tip: str = "tip",
    body: list[str] | None = None,
    *,
    individual: str | None = None,
    image_size: tuple[int, int] | None = None,
    unit_m: float = 1.0,
    undistort: bool = True,
) -> Sequence:
    """Build a `Sequence` from one DeepLabCut file per camera and a calibration.

    Keypoints with ``likelihood < likelihood_threshold``, or a NaN coordinate or
    likelihood, are marked not valid (their pixels set to ``(0, 0)``, as the contract's
    validator does for non-finite pixels).  If the
    calibration holds non-zero distortion coefficients for a camera (and ``undistort``
    is True) that camera's keypoints are undistorted with
    ``cv2.undistortPoints(..., P=K)``, so the returned pixels follow the pinhole model
    ``K`` of the sequence; this is logged at INFO level.

    Args:
      camera_files: DLC ``.csv`` / ``.h5`` files, one per camera, in the calibration's
        camera order; all with the same number of frames.
      calibration: calibration file, see `read_calibration`.
      radius_m: needle circle radius (metres, > 0).
      arc_rad: needle arc from tail to tip (radians, in (0, 2 pi)).
      actions: optional CSV of T rows ``[db (m), dq (axis-angle rad)]``, see
        `read_actions`.
      likelihood_threshold: keypoints below it are not valid.
      tail: body-part name of the needle end attached to the thread.
      tip: body-part name of the sharp end.
      body: body-part names of the body points (the M slots, in this order);
        default: every other body part of the first file, in file order.
      individual: for multi-animal DLC files, the individual to use.
      image_size: ``(width, height)`` when the calibration does not store it.
      unit_m: metres per length unit of the calibration's translations.
      undistort: undistort keypoints when the calibration has distortion.

    Returns:
      A `Sequence`, checked and normalised by `jaxneedle.contract.validate_sequence`.

    Raises:
      ValueError: camera count / frame count mismatches, unknown body parts, bad
        files (see `read_dlc`, `read_calibration`, `read_actions`).
    """
    files = [os.fspath(f) for f in camera_files]
    if not files:
        raise ValueError("camera_files: expected at least one DLC file, got none")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m: expected a positive finite number, got {radius_m}")
    if not (math.isfinite(arc_rad) and 0 < arc_rad < 2 * math.pi):
        raise ValueError(f"arc_rad: expected a value in (0, 2 pi), got {arc_rad}")
    if not (math.isfinite(likelihood_threshold) and 0.0 <= likelihood_threshold <= 1.0):
        raise ValueError(
            f"likelihood_threshold: expected a value in [0, 1], got {likelihood_threshold}"
        )
    cal = read_calibration(calibration, image_size=image_size, unit_m=unit_m)
    num_cameras = cal.intrinsics.shape[0]
    if len(files) != num_cameras:
        raise ValueError(
            f"camera_files: expected {num_cameras} files (one per calibrated camera), "
            f"got {len(files)}"
        )
    tables = [read_dlc(f, individual=individual) for f in files]
    num_frames = tables[0].xy.shape[0]
    for f, table in zip(files, tables, strict=True):
        if table.xy.shape[0] != num_frames:
            raise ValueError(
                f"camera_files: {files[0]} has {num_frames} frames but {f} has {table.xy.shape[0]}"
            )
    if num_frames == 0:
        raise ValueError(f"camera_files: {files[0]} has no frames")
    if body is None:
        body = [p for p in tables[0].bodyparts if p not in (tail, tip)]
    body = list(body)
    if tail == tip or tail in body or tip in body or len(set(body)) != len(body):
        raise ValueError(f"body parts: tail {tail!r}, tip {tip!r} and body {body} must be distinct")
    wanted = [tail, tip, *body]
    num_body = len(body)
    pts = np.zeros((num_frames, num_cameras, 2 + num_body, 2))
    valid = np.zeros((num_frames, num_cameras, 2 + num_body), dtype=bool)
    for c, (f, table) in enumerate(zip(files, tables, strict=True)):
        missing = [p for p in wanted if p not in table.bodyparts]
        if missing:
            raise ValueError(
                f"{f}: body part(s) {missing} not found, file has {list(table.bodyparts)}"
            )
        idx = [table.bodyparts.index(p) for p in wanted]
        xy = table.xy[:, idx]
        lik = table.likelihood[:, idx]
        ok = np.all(np.isfinite(xy), axis=-1) & np.isfinite(lik) & (lik >= likelihood_threshold)
        dist = cal.distortion[c]
        if undistort and np.any(dist != 0) and np.any(ok):
            _log.info("%s: undistorting keypoints with the calibration's distortion", f)
            k = cal.intrinsics[c]
            src = xy[ok].reshape(-1, 1, 2)
            xy = xy.copy()
            xy[ok] = cv2.undistortPoints(src, k, dist, P=k).reshape(-1, 2)
        pts[:, c] = np.where(ok[..., None], xy, 0.0)
        valid[:, c] = ok
    act = None if actions is None else read_actions(actions, num_frames)
    seq = Sequence(
        intrinsics=cal.intrinsics,
        extrinsics=cal.extrinsics,
        image_size=cal.image_size,
        needle_radius=float(radius_m),
        needle_arc=float(arc_rad),
        tail=pts[:, :, 0],
        tail_valid=valid[:, :, 0],
        tip=pts[:, :, 1],
        tip_valid=valid[:, :, 1],
        body=pts[:, :, 2:],
        body_valid=valid[:, :, 2:],
        actions=act,
    )
    return validate_sequence(seq)
