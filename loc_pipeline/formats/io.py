"""hloc's file formats: features/matches h5 layouts, pairs, query lists with intrinsics, pose results.

Every reader names the file (and line or key) it fails on; every writer is atomic (temporary file + rename),
so a crash never leaves a half-written text file behind, and a full disk raises :class:`DiskFullError`
naming the file, with the temporary file removed.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import h5py
import numpy as np
import pycolmap

from matchers.base import UserError


class FormatError(UserError, ValueError):
    """A file that does not hold what its format promises; the message names the file and the place."""


class MissingFileError(UserError, FileNotFoundError):
    """An input file that does not exist; the message names it."""


class MissingItemError(UserError, KeyError):
    """An image or pair that a features or matches file does not hold; the message names both."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class DiskFullError(UserError, OSError):
    """No space left (or the quota used up) where an output is written. What was finished stays on disk and
    the half-written file is removed, so rerunning the same command once there is space resumes."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def disk_full_error(path: Path | None, err: OSError, written: int | None = None) -> DiskFullError:
    """A one-line DiskFullError naming ``path`` (None: unknown), how much of it was ``written``, the free space
    of its folder and that a rerun resumes."""
    details = [] if err.strerror in (None, os.strerror(errno.ENOSPC)) else [err.strerror]
    if written is not None:
        details.append(f"{written / 2 ** 20:.1f} MiB of it written")
    if path:
        try:
            details.append(f"{shutil.disk_usage(Path(path).parent).free / 2 ** 20:.1f} MiB free in {Path(path).parent}")
        except OSError:
            pass
    where = f" writing {path}" if path else ""
    full = DiskFullError(f"no space left on the device{where}" + (f" ({', '.join(details)})" if details else "")
                         + "; free some space or pass another --outputs, then rerun the same command: it resumes "
                         "from the files already finished")
    full.errno = err.errno
    full.filename = str(path) if path else None
    return full


@contextmanager
def reporting_full_disk(path: Path) -> Iterator[None]:
    """Turn an ENOSPC/EDQUOT ``OSError`` raised in the block into a DiskFullError naming ``path``."""
    try:
        yield
    except DiskFullError:
        raise
    except OSError as err:
        if err.errno in DISK_FULL_ERRNOS:
            raise disk_full_error(path, err) from err
        raise


LOW_SPACE_BYTES = 1 << 20
"""Below this much free space a pycolmap write error is taken for a full disk (pycolmap says nothing of ENOSPC)."""


@contextmanager
def reporting_full_disk_in_pycolmap(path: Path) -> Iterator[None]:
    """pycolmap's writes to ``path`` (a database, a model) in the block: its RuntimeError when the disk is full
    ("database or disk is full", or an error with under ``LOW_SPACE_BYTES`` free in the folder) becomes a
    DiskFullError naming ``path``; an OSError is handled as in :func:`reporting_full_disk`."""
    with reporting_full_disk(path):
        try:
            yield
        except RuntimeError as err:
            try:
                low = shutil.disk_usage(Path(path).parent).free < LOW_SPACE_BYTES
            except OSError:
                low = False
            if "disk is full" in str(err) or low:
                raise disk_full_error(path, OSError(errno.ENOSPC, f"pycolmap: {err}")) from err
            raise


def write_model(rec: pycolmap.Reconstruction, folder: Path) -> None:
    """``rec.write(folder)`` with the sizes of its files checked: pycolmap truncates them without an error when
    the disk fills up (and reading a truncated file back can allocate without bound). A short file removes the
    model and raises DiskFullError."""
    folder = Path(folder)
    with reporting_full_disk_in_pycolmap(folder / "points3D.bin"):
        folder.mkdir(parents=True, exist_ok=True)
        rec.write(str(folder))
    for name, expected in model_file_sizes(rec).items():
        size = (folder / name).stat().st_size if (folder / name).exists() else 0
        if size != expected:
            for stale in ("cameras", "images", "points3D", "frames", "rigs"):
                (folder / f"{stale}.bin").unlink(missing_ok=True)
            raise disk_full_error(folder / name, OSError(
                errno.ENOSPC, f"pycolmap wrote {size} of its {expected} bytes, as it does on a full disk"))


def model_file_sizes(rec: pycolmap.Reconstruction) -> dict[str, int]:
    """The sizes of COLMAP's binary ``cameras.bin``, ``images.bin`` and ``points3D.bin`` for ``rec``: a count,
    then per camera id, model, width, height and the parameters; per image id, pose, camera id, the name with its
    NUL and the 2D points (x, y, 3D id); per point id, xyz, colour, error and the track (image id, 2D index)."""
    return {"cameras.bin": 8 + sum(24 + 8 * len(cam.params) for cam in rec.cameras.values()),
            "images.bin": 8 + sum(73 + len(im.name.encode()) + 24 * im.num_points2D() for im in rec.images.values()),
            "points3D.bin": 8 + sum(51 + 8 * pt.track.length() for pt in rec.points3D.values())}


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: both names with '/' replaced by '-', joined by ``separator``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy flat pair key (``_`` separator), still readable."""
    return names_to_pair(name0, name1, separator="_")


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    with reporting_full_disk(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def atomic_write_json(path: Path, data) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


# --------------------------------------------------------------------------------------------------- h5 readers
def open_h5(path: Path, mode: str = "r") -> h5py.File:
    """Open an h5 file, turning h5py's cryptic errors on missing or truncated files into FormatError."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise MissingFileError(f"{path}: no such file")
    try:
        return h5py.File(path, mode, libver="latest")
    except OSError as err:
        raise FormatError(f"{path}: not a readable HDF5 file ({err}); delete it and rerun") from err


def list_h5_names(path: Path) -> list[str]:
    """Names of the items of a features or matches file: every group that holds datasets (hloc's rule)."""
    names: set[str] = set()
    with open_h5(path) as f:
        f.visititems(lambda key, obj: names.add(obj.parent.name.strip("/")) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def h5_differences(path_a: Path, path_b: Path, limit: int = 10) -> list[str]:
    """How two features or matches files differ (datasets, their values, dtypes and attributes), at most
    ``limit`` lines; empty when they hold the same data (the order items were written in does not count)."""
    def contents(path):
        items = {}
        with open_h5(path) as f:
            f.visititems(lambda key, obj: items.__setitem__(key, (obj[()], dict(obj.attrs)))
                         if isinstance(obj, h5py.Dataset) else None)
        return items
    a, b = contents(path_a), contents(path_b)
    out = [f"{key}: only in {path_a}" for key in sorted(set(a) - set(b))]
    out += [f"{key}: only in {path_b}" for key in sorted(set(b) - set(a))]
    for key in sorted(set(a) & set(b)):
        (va, attrs_a), (vb, attrs_b) = a[key], b[key]
        if va.dtype != vb.dtype or va.shape != vb.shape or not np.array_equal(va, vb):
            out.append(f"{key}: values differ ({va.dtype}{va.shape} vs {vb.dtype}{vb.shape})")
        elif {k: np.asarray(v).tolist() for k, v in attrs_a.items()} != {k: np.asarray(v).tolist()
                                                                          for k, v in attrs_b.items()}:
            out.append(f"{key}: attributes differ ({attrs_a} vs {attrs_b})")
    return out[:limit]


def read_features(path: Path, name: str, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """All datasets (or ``keys``) of image ``name`` in a features file."""
    with open_h5(path) as f:
        if name not in f:
            raise MissingItemError(f"{path}: no features for image '{name}' (names are paths relative to the image "
                                   "folder)")
        group = f[name]
        keys = list(group.keys()) if keys is None else keys
        return {k: group[k][()] for k in keys}


def get_keypoints(path: Path, name: str) -> np.ndarray:
    """Keypoints (N, 2) of ``name`` in hloc's convention (centre of the top-left pixel = (0, 0))."""
    return read_features(path, name, ["keypoints"])["keypoints"].astype(np.float64)


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of the pair in a matches file and whether it is stored reversed, trying hloc's four key forms."""
    for key, reverse in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
                         (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True)):
        if key in hfile and isinstance(hfile[key], h5py.Group) and "matches0" in hfile[key]:
            return key, reverse
    raise MissingItemError(f"{hfile.filename}: no matches for pair ({name0}, {name1}); was it matched with another "
                           "pairs file?")


def get_matches(source: Path | h5py.File, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches (M, 2) [index in name0, index in name1] and their scores (M,), as hloc's get_matches.

    ``source`` is a matches file path or an already open h5py.File (to read many pairs cheaply).
    """
    if isinstance(source, h5py.File):
        key, reverse = find_pair(source, name0, name1)
        matches = source[key]["matches0"][()]
        scores = source[key]["matching_scores0"][()]
    else:
        with open_h5(source) as f:
            return get_matches(f, name0, name1)
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1).astype(np.int64)
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores[idx].astype(np.float32)


def check_provenance(path: Path, config: dict, what: str) -> None:
    """Refuse to reuse an h5 file made with another config, saying which keys differ."""
    with open_h5(path) as f:
        stored = f.attrs.get("config")
    if stored is None:
        raise FormatError(f"{path}: has no 'config' attribute (not written by loc_pipeline?); use --overwrite")
    stored = json.loads(stored)
    if stored != config:
        diff = sorted(set(_flatten(stored).items()) ^ set(_flatten(config).items()))
        keys = sorted({k for k, _ in diff})
        details = "; ".join(f"{k}: file has {_flatten(stored).get(k)!r}, config has {_flatten(config).get(k)!r}" for k in keys)
        raise FormatError(f"{path}: {what} made with a different config ({details}); "
                          "use --overwrite to recompute or another --outputs folder")


def config_hash(config: dict) -> str:
    import hashlib
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def _flatten(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v)
    return out


# --------------------------------------------------------------------------------------------------- text formats
def read_pairs(path: Path) -> list[tuple[str, str]]:
    """Pairs file: one ``name0 name1`` per line (hloc); blank lines and ``#`` comments skipped."""
    return [(parts[0], parts[1]) for _, parts in data_lines(path, "pairs file", 2, "name0 name1")]


def data_lines(path: Path, what: str, min_fields: int, expected: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every line of a text file that is not blank or a ``#`` comment; a missing file or
    a line with fewer than ``min_fields`` fields is refused naming the file (and line)."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: {what} not found")
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < min_fields:
            raise FormatError(f"{path}:{i}: expected '{expected}', got {line!r}")
        out.append((i, parts))
    return out


def write_pairs(path: Path, pairs: Iterable[tuple[str, str]]) -> Path:
    atomic_write_text(Path(path), "".join(f"{a} {b}\n" for a, b in pairs))
    return Path(path)


def parse_retrieval(path: Path) -> dict[str, list[str]]:
    """``{query: [db, ...]}`` in file order, from a pairs or retrieval file."""
    retrieval: dict[str, list[str]] = {}
    for q, r in read_pairs(path):
        retrieval.setdefault(q, []).append(r)
    return retrieval


def read_query_list(path: Path, allow_empty: bool = False) -> list[tuple[str, pycolmap.Camera]]:
    """Query list with intrinsics: ``name MODEL WIDTH HEIGHT params...`` per line (Aachen, hloc)."""
    path = Path(path)
    queries = []
    for i, parts in data_lines(path, "query list", 5, "name MODEL WIDTH HEIGHT params..."):
        name, model, width, height, *params = parts
        try:
            camera = pycolmap.Camera(model=model, width=int(width), height=int(height),
                                     params=np.array(params, dtype=np.float64))
        except (ValueError, TypeError, RuntimeError) as err:
            raise FormatError(f"{path}:{i}: invalid camera {model} {width} {height} {params}: {err}") from err
        queries.append((name, camera))
    if not queries and not allow_empty:
        raise FormatError(f"{path}: the query list is empty")
    return queries


def write_query_list(path: Path, queries: Iterable[tuple[str, pycolmap.Camera]]) -> Path:
    lines = []
    for name, cam in queries:
        params = " ".join(repr(float(p)) for p in cam.params)
        lines.append(f"{name} {cam.model.name} {cam.width} {cam.height} {params}\n")
    atomic_write_text(Path(path), "".join(lines))
    return Path(path)


def pose_to_line(name: str, cam_from_world: pycolmap.Rigid3d) -> str:
    qx, qy, qz, qw = (float(v) for v in cam_from_world.rotation.quat)
    tx, ty, tz = (float(v) for v in cam_from_world.translation)
    return f"{name} {qw!r} {qx!r} {qy!r} {qz!r} {tx!r} {ty!r} {tz!r}\n"


def write_poses(path: Path, poses: dict[str, pycolmap.Rigid3d], basename: bool = True) -> Path:
    """hloc results: ``name qw qx qy qz tx ty tz`` (world-to-camera); ``basename`` as hloc/Aachen do.

    Where two images share a basename (``images/0000.jpg`` and ``night/images/0000.jpg``), every name is
    written whole, so that no pose overwrites another.
    """
    bases = [name.split("/")[-1] for name in poses]
    if basename and len(set(bases)) < len(bases):
        basename = False
    lines = [pose_to_line(name.split("/")[-1] if basename else name, pose) for name, pose in poses.items()]
    atomic_write_text(Path(path), "".join(lines))
    return Path(path)


def read_poses(path: Path) -> dict[str, pycolmap.Rigid3d]:
    """Read a results / ground-truth file in hloc's format, keyed by the name as written."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: poses file not found")
    poses = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise FormatError(f"{path}:{i}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        try:
            qw, qx, qy, qz, tx, ty, tz = map(float, parts[1:])
        except ValueError as err:
            raise FormatError(f"{path}:{i}: non-numeric pose: {line!r}") from err
        q = np.array([qx, qy, qz, qw])
        if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-8:
            raise FormatError(f"{path}:{i}: invalid quaternion in {line!r}")
        poses[parts[0]] = pycolmap.Rigid3d(pycolmap.Rotation3d(q / np.linalg.norm(q)), np.array([tx, ty, tz]))
    return poses


def unique_pairs(pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs without self-pairs, duplicates and reversed duplicates, in first-seen order."""
    seen: set[tuple[str, str]] = set()
    out = []
    for a, b in pairs:
        if a == b or (a, b) in seen or (b, a) in seen:
            continue
        seen.add((a, b))
        out.append((a, b))
    return out
