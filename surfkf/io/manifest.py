"""Sequences of range frames: from files, folders, JSON manifests and Stanford ``.conf`` files.

A :class:`Sequence` describes the frames and loads nothing until asked: ``frame.load()`` reads
one frame's points in world coordinates, so a long sequence never sits in memory.

Manifest format (JSON; relative paths resolve against the manifest's folder)::

    {
      "version": 1,                                   # optional, must be 1
      "comment": "...",                               # optional, ignored
      "sensor": {"sigma": 0.001,                      # optional defaults for every frame
                 "intrinsics": {...}, "depth_scale": 1000.0},
      "frames": [
        {"points": "scan_000.ply", "pose": [[...4x4...]], "sigma": 0.0005, "time": 0.0},
        {"points": null},                             # an empty frame (no measurement)
        {"depth": "d_001.png", "intrinsics": {"width": 640, "height": 480,
         "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}, "depth_scale": 1000.0,
         "pose": [[...]]}
      ]
    }

``pose`` maps sensor to world coordinates (default identity); the sensor origin in world is
its translation.  ``time`` is in seconds (default: the frame's index in the whole sequence)
and must not decrease; frames may share a time.  ``sigma`` (> 0) is the range noise standard
deviation; a frame's own value beats ``sensor.sigma``, which beats ``default_sigma``.

Stanford ``.conf`` (Stanford 3D Scanning Repository): ``bmesh FILE tx ty tz qx qy qz qw``
lines, quaternion scalar last, scan-to-world ``p_w = R(q)^T p + t`` (``camera`` lines are the
viewer's camera and are ignored).  The scanner looks along each scan frame's -z axis
(``Frame.parallel_view``; checked on the bunny: 97 % of the true normals have n_z > 0 in the scan frame).
"""

from __future__ import annotations

import collections.abc
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from numbers import Real
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError, MissingInputError
from ..validate import as_pose, as_positive
from ._files import input_file, parse_guard, suffix
from .depth import Intrinsics, png_size, read_depth_png
from .readers import POINT_EXTENSIONS, PointSet, read_depth, read_points

__all__ = [
    "Frame",
    "Sequence",
    "load_sequence",
    "read_stanford_conf",
    "quaternion_matrix",
    "natural_key",
    "MANIFEST_VERSION",
]

MANIFEST_VERSION = 1
_TOP_KEYS = {"version", "comment", "sensor", "frames"}
_SENSOR_KEYS = {"sigma", "intrinsics", "depth_scale", "comment"}
_FRAME_KEYS = {"points", "depth", "pose", "sigma", "time", "intrinsics", "depth_scale", "comment"}
_MAX_MANIFEST_BYTES = 256 << 20


@dataclass(frozen=True, eq=False)
class Frame:
    """One range frame of a sequence (data loaded on demand).

    Attributes
    ----------
    index : int
        Position in the sequence.
    time : float
        Seconds.
    pose : (4, 4) float64
        Sensor-to-world rigid transform.
    sigma : float or None
        Range noise standard deviation, if known.
    kind : {'points', 'depth'}
    source : Path or None
        The point/depth file (None for an empty ``"points": null`` frame).
    intrinsics, depth_scale
        Camera model of depth frames (None for point frames).
    origin_note : str
        Where the frame was declared (manifest/conf path and frame number), for messages.
    parallel_view : bool
        The scanner looks along the sensor frame's -z axis from far away (Stanford ``.conf``
        scans: Cyberware range images), so the direction toward the sensor is the pose's +z
        axis for every point, not the direction to the pose translation.
    sensor_known : bool
        Whether the pose says where the sensor was (manifests, depth frames, ``.conf``); bare
        point files and folders of them have an identity pose that only means "already in
        world coordinates".
    """

    index: int
    time: float
    pose: np.ndarray
    sigma: float | None
    kind: str
    source: Path | None
    intrinsics: Intrinsics | None = None
    depth_scale: float | None = None
    origin_note: str = ""
    parallel_view: bool = False
    sensor_known: bool = True

    def toward_sensor(self, points) -> np.ndarray:
        """Unit vectors ``(n, 3) float64`` from world-frame ``points`` toward the sensor.

        Used to orient surface normals (a scan sees the side of the surface that faces it).
        """
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.parallel_view:
            return np.broadcast_to(self.pose[:3, 2], P.shape).copy()
        D = self.pose[:3, 3] - P
        n = np.linalg.norm(D, axis=1, keepdims=True)
        return D / np.where(n > 0, n, 1.0)

    @property
    def origin(self) -> np.ndarray:
        """Sensor position in world coordinates, ``(3,) float64`` (the pose translation)."""
        return self.pose[:3, 3].copy()

    @property
    def sensor_position(self) -> np.ndarray | None:
        """Where the sensor was, ``(3,) float64``, or None when the pose does not say (bare point
        files: ``sensor_known`` false; parallel-view scanners: the translation is only the scan
        frame's origin)."""
        return self.origin if self.sensor_known and not self.parallel_view else None

    @property
    def is_empty(self) -> bool:
        """True for a declared-empty frame (``"points": null``); files may still turn out empty."""
        return self.source is None

    def read(self) -> PointSet:
        """Points in the SENSOR frame (with ``uv`` for depth frames)."""
        if self.source is None:
            return PointSet(np.zeros((0, 3)), None, 0, None)
        if self.kind == "depth":
            return read_depth(self.source, self.intrinsics, self.depth_scale)
        return read_points(self.source)

    def load(self) -> np.ndarray:
        """Points in WORLD coordinates, ``(n, 3) float64`` (a new array on every call)."""
        P = self.read().points
        return P @ self.pose[:3, :3].T + self.pose[:3, 3]

    def depth_image(self) -> np.ndarray:
        """Metric depth ``(height, width) float64`` (0 = no measurement); depth frames only."""
        if self.kind != "depth":
            raise InputError(f"{self.origin_note}: frame {self.index} is a point frame, it has no depth image")
        raw = read_depth_png(self.source, shape=(self.intrinsics.height, self.intrinsics.width))
        return raw.astype(np.float64) / self.depth_scale

    def describe(self) -> dict:
        """JSON-able description (used by :meth:`Sequence.fingerprint` and run reports)."""
        d = {
            "index": self.index,
            "time": self.time,
            "kind": self.kind,
            "file": None if self.source is None else self.source.name,
            "pose": self.pose.tolist(),
            "sigma": self.sigma,
        }
        if self.kind == "depth":
            d["intrinsics"] = self.intrinsics.to_dict()
            d["depth_scale"] = self.depth_scale
        return d


class Sequence(collections.abc.Sequence):
    """An ordered, immutable list of :class:`Frame` objects.

    Parameters
    ----------
    frames : iterable of Frame
    inputs : list of Path
        What the sequence was loaded from (for reports).
    """

    def __init__(self, frames, inputs=()):
        self._frames = tuple(frames)
        self.inputs = tuple(Path(p) for p in inputs)
        self._hash_cache: dict = {}

    @property
    def frames(self) -> tuple[Frame, ...]:
        return self._frames

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return Sequence(self._frames[i], self.inputs)
        return self._frames[i]

    def __repr__(self) -> str:
        return f"Sequence({len(self)} frames from {[str(p) for p in self.inputs]})"

    def describe(self) -> list[dict]:
        return [f.describe() for f in self._frames]

    def fingerprint(self) -> str:
        """sha256 hex digest of the frame descriptions and every file's size and content.

        Equal fingerprints mean the same frames (poses, times, sigmas, camera models) and the
        same bytes in every data file, so a resumed run can refuse changed inputs.  File names
        enter, folders and mtimes do not: a copied or moved data set keeps its fingerprint.
        """
        h = hashlib.sha256()
        h.update(b"surfkf-sequence-v1\n")
        h.update(json.dumps(self.describe(), sort_keys=True).encode("utf-8"))
        for f in self._frames:
            if f.source is None:
                h.update(b"\nnone")
                continue
            size, digest = self._file_digest(f.source)
            h.update(f"\n{size}:{digest}".encode("ascii"))
        return h.hexdigest()

    def _file_digest(self, p: Path) -> tuple[int, str]:
        key = str(p)
        if key not in self._hash_cache:
            with parse_guard(p, "data"):
                d = hashlib.sha256()
                size = 0
                with open(p, "rb") as fh:
                    while chunk := fh.read(1 << 20):
                        d.update(chunk)
                        size += len(chunk)
            self._hash_cache[key] = (size, d.hexdigest())
        return self._hash_cache[key]


# ------------------------------------------------------------------------------------- loading


def natural_key(name: str):
    """Sort key that orders embedded numbers numerically: scan2 < scan10."""
    parts = re.split(r"(\d+)", name)
    return [int(t) if i % 2 else t.lower() for i, t in enumerate(parts)], name


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix ``R : (3, 3) float64`` of a unit quaternion ``q = (qx, qy, qz, qw)`` (scalar last).

    Hamilton convention, active rotation: ``R @ v`` rotates ``v`` by ``q``.
    """
    x, y, z, w = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def read_stanford_conf(path) -> list[tuple[Path, np.ndarray]]:
    """``(scan path, T_world_from_scan (4, 4))`` for every ``bmesh`` line of a Stanford .conf.

    ``T = [[R(q)^T, t], [0, 0, 0, 1]]``, i.e. ``p_w = R(q)^T p + t`` with ``q = (qx, qy, qz, qw)``.
    Quaternions must have unit norm to 1e-3 and are then normalised.

    Raises
    ------
    MissingInputError, FormatError, InputError
    """
    p = input_file(path, "Stanford .conf file")
    with parse_guard(p, ".conf"):
        text = p.read_bytes().decode("utf-8")
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#") or tok[0] == "camera":
            continue
        where = f"{p}: line {lineno}"
        if tok[0] != "bmesh":
            raise FormatError(f"{where}: expected 'bmesh FILE tx ty tz qx qy qz qw' or 'camera ...', got {tok[0]!r}")
        if len(tok) != 9:
            raise FormatError(f"{where}: 'bmesh' needs a file name and 7 numbers, got {len(tok) - 1} fields")
        try:
            t = np.array([float(v) for v in tok[2:5]])
            q = np.array([float(v) for v in tok[5:9]])
        except ValueError as exc:
            raise FormatError(f"{where}: {exc}") from None
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise InputError(f"{where}: pose contains NaN or inf")
        nq = float(np.linalg.norm(q))
        if abs(nq - 1.0) > 1e-3:
            raise InputError(f"{where}: quaternion (qx qy qz qw) has norm {nq:.6g}, expected 1")
        T = np.eye(4)
        T[:3, :3] = quaternion_matrix(q / nq).T
        T[:3, 3] = t
        scan = Path(tok[1])
        out.append((scan if scan.is_absolute() else p.parent / scan, as_pose(T, f"{where}: pose")))
    return out


@dataclass
class _Spec:
    """A frame before global numbering/time checks."""

    kind: str
    source: Path | None
    pose: np.ndarray
    sigma: float | None
    time: float | None
    where: str
    intrinsics: Intrinsics | None = None
    depth_scale: float | None = None
    parallel_view: bool = False
    sensor_known: bool = True


def load_sequence(inputs, *, default_sigma: float | None = None) -> Sequence:
    """Build a :class:`Sequence` from files, folders, JSON manifests and Stanford .conf files.

    Parameters
    ----------
    inputs : str, Path, or list of them
        Each one is a point-cloud file (.ply .pcd .xyz .txt .npy .npz; identity pose), a folder
        (its point-cloud files in natural order: scan2 before scan10; other files ignored), a
        ``.json`` manifest, or a Stanford ``.conf``.  Frames are concatenated in input order.
    default_sigma : float, optional
        Noise standard deviation for frames whose manifest gives none.

    Returns
    -------
    Sequence
        Every referenced file is checked to exist (and depth PNG sizes against the intrinsics)
        here, so a long run does not fail at frame 900; point data is read only by ``load()``.

    Raises
    ------
    MissingInputError
        An input or a referenced file does not exist.
    FormatError
        Malformed JSON (with line and column), unknown keys, wrong types, unsupported extension,
        a bad .conf line.
    InputError
        A pose that is not a finite rigid 4x4, sigma <= 0, non-finite or decreasing times, or
        no frames at all.
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    if not isinstance(inputs, (list, tuple)):
        raise InputError(f"inputs: expected a path or a list of paths, got {type(inputs).__name__}")
    dsig = None if default_sigma is None else as_positive(default_sigma, "default_sigma")
    specs: list[_Spec] = []
    for item in inputs:
        if not isinstance(item, (str, os.PathLike)):
            raise InputError(f"inputs: expected paths, got {type(item).__name__}")
        p = Path(item)
        if not p.exists():
            raise MissingInputError(f"{p}: input not found")
        if p.is_dir():
            specs += _folder_specs(p)
        elif suffix(p) == ".json":
            specs += _manifest_specs(p)
        elif suffix(p) == ".conf":
            specs += [_Spec("points", s, T, None, None, f"{p}: scan {i} ({s.name})", parallel_view=True)
                      for i, (s, T) in enumerate(read_stanford_conf(p))]
        elif suffix(p) in POINT_EXTENSIONS:
            specs.append(_Spec("points", p, np.eye(4), None, None, str(p), sensor_known=False))
        else:
            raise FormatError(
                f"{p}: unsupported input extension {p.suffix or '(none)'!r}; expected a folder, .json, .conf "
                f"or one of {POINT_EXTENSIONS}"
            )
    if not specs:
        raise InputError(f"no frames in inputs {[str(i) for i in inputs]}")
    frames = []
    prev = -math.inf
    for i, s in enumerate(specs):
        t = float(i) if s.time is None else s.time
        if t < prev:
            raise InputError(f"{s.where}: time {t:g} is earlier than the previous frame's time {prev:g} (times must not decrease)")
        prev = t
        if s.source is not None:
            _check_source(s)
        pose = np.array(s.pose, dtype=np.float64)
        pose.setflags(write=False)  # frames are shared, immutable descriptions
        frames.append(Frame(i, t, pose, s.sigma if s.sigma is not None else dsig, s.kind, s.source,
                            s.intrinsics, s.depth_scale, s.where, s.parallel_view, s.sensor_known))
    return Sequence(frames, [Path(x) for x in inputs])


def _check_source(s: _Spec) -> None:
    if not s.source.exists():
        raise MissingInputError(f"{s.where}: {s.kind} file not found: {s.source}")
    if s.source.is_dir():
        raise InputError(f"{s.where}: {s.source} is a folder, expected a file")
    if s.kind == "points" and suffix(s.source) not in POINT_EXTENSIONS:
        raise FormatError(f"{s.where}: unsupported point-cloud extension {s.source.suffix!r} "
                          f"(expected one of {POINT_EXTENSIONS})")
    if s.kind == "depth":
        w, h = png_size(s.source)
        K = s.intrinsics
        if (w, h) != (K.width, K.height):
            raise InputError(f"{s.where}: depth image {s.source} is {w}x{h}, intrinsics say {K.width}x{K.height}")


def _folder_specs(d: Path) -> list[_Spec]:
    files = [c for c in d.iterdir() if c.is_file() and suffix(c) in POINT_EXTENSIONS and not c.name.startswith(".")]
    if not files:
        raise InputError(f"{d}: folder holds no point-cloud files ({', '.join(POINT_EXTENSIONS)})")
    files.sort(key=lambda c: natural_key(c.name))
    return [_Spec("points", c, np.eye(4), None, None, str(c), sensor_known=False) for c in files]


def _type_name(v) -> str:
    names = {dict: "object", list: "array", str: "string", bool: "boolean", int: "number", float: "number"}
    return "null" if v is None else names.get(type(v), type(v).__name__)


def _manifest_specs(p: Path) -> list[_Spec]:
    with parse_guard(p, "JSON manifest"):
        if p.stat().st_size > _MAX_MANIFEST_BYTES:
            raise FormatError(f"{p}: manifest larger than {_MAX_MANIFEST_BYTES} bytes")
        raw = p.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: manifest is not UTF-8 text ({exc})") from None
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise FormatError(f"{p}: key {exc.args[0]!r} appears twice in one JSON object") from None
    except json.JSONDecodeError as exc:
        raise FormatError(f"{p}: malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise FormatError(f"{p}: JSON nested too deeply") from None
    if not isinstance(doc, dict):
        raise FormatError(f"{p}: manifest must be a JSON object with a 'frames' list, got {_type_name(doc)}")
    _no_unknown(doc, _TOP_KEYS, f"{p}")
    if "version" in doc and (type(doc["version"]) is not int or doc["version"] != MANIFEST_VERSION):
        raise FormatError(f"{p}: 'version' must be {MANIFEST_VERSION}, got {doc['version']!r}")
    sensor = doc.get("sensor", {})
    if not isinstance(sensor, dict):
        raise FormatError(f"{p}: 'sensor' must be an object, got {_type_name(sensor)}")
    _no_unknown(sensor, _SENSOR_KEYS, f"{p}: 'sensor'")
    s_sigma = _sigma(sensor, f"{p}: 'sensor'")
    s_K = _intrinsics(sensor, f"{p}: 'sensor'")
    s_scale = _depth_scale(sensor, f"{p}: 'sensor'")
    if "frames" not in doc:
        raise FormatError(f"{p}: manifest has no 'frames' list")
    frames = doc["frames"]
    if not isinstance(frames, list):
        raise FormatError(f"{p}: 'frames' must be an array, got {_type_name(frames)}")
    if not frames:
        raise InputError(f"{p}: 'frames' is empty")
    out = []
    for i, fr in enumerate(frames):
        where = f"{p}: frame {i}"
        if not isinstance(fr, dict):
            raise FormatError(f"{where}: must be an object, got {_type_name(fr)}")
        _no_unknown(fr, _FRAME_KEYS, where)
        has_p, has_d = "points" in fr, "depth" in fr
        if has_p == has_d:
            raise FormatError(f"{where}: needs exactly one of 'points' or 'depth'")
        key = "points" if has_p else "depth"
        val = fr[key]
        if not (isinstance(val, str) or (val is None and key == "points")):
            want = "a file name or null" if key == "points" else "a file name"
            raise FormatError(f"{where}: '{key}' must be {want}, got {_type_name(val)}")
        if isinstance(val, str) and not val.strip():
            raise FormatError(f"{where}: '{key}' is an empty string")
        source = None if val is None else _resolve(p, val)
        pose = as_pose(fr["pose"], f"{where}: 'pose'") if "pose" in fr else np.eye(4)
        sigma = _sigma(fr, where)
        time = None
        if "time" in fr:
            t = fr["time"]
            if isinstance(t, bool) or not isinstance(t, Real) or not math.isfinite(t):
                raise InputError(f"{where}: 'time' must be a finite number of seconds, got {t!r}")
            time = float(t)
        if key == "points":
            for k in ("intrinsics", "depth_scale"):
                if k in fr:
                    raise FormatError(f"{where}: '{k}' only applies to depth frames")
            out.append(_Spec("points", source, pose, sigma if sigma is not None else s_sigma, time, where))
            continue
        K = _intrinsics(fr, where) or s_K
        scale = _depth_scale(fr, where) or s_scale
        if K is None:
            raise FormatError(f"{where}: depth frame needs 'intrinsics' (in the frame or in 'sensor')")
        if scale is None:
            raise FormatError(f"{where}: depth frame needs 'depth_scale' (in the frame or in 'sensor')")
        out.append(_Spec("depth", source, pose, sigma if sigma is not None else s_sigma, time, where, K, scale))
    return out


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise _DuplicateKey(k)
        d[k] = v
    return d


def _no_unknown(d: dict, allowed: set, where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise FormatError(f"{where}: unknown key(s) {extra}; allowed: {sorted(allowed)}")


def _sigma(d: dict, where: str) -> float | None:
    if "sigma" not in d or d["sigma"] is None:
        return None
    return as_positive(d["sigma"], f"{where}: 'sigma'")


def _depth_scale(d: dict, where: str) -> float | None:
    if "depth_scale" not in d:
        return None
    return as_positive(d["depth_scale"], f"{where}: 'depth_scale'")


def _intrinsics(d: dict, where: str) -> Intrinsics | None:
    if "intrinsics" not in d:
        return None
    return Intrinsics.from_dict(d["intrinsics"], f"{where}: 'intrinsics'")


def _resolve(manifest: Path, name: str) -> Path:
    q = Path(name)
    return q if q.is_absolute() else manifest.parent / q
