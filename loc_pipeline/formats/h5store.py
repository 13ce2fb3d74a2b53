"""Crash-safe, resumable writing of hloc-layout h5 files.

(``LOC_PIPELINE_FLUSH_ITEMS`` overrides how many items a part holds; the crash tests make parts small.)

Items (an image's features, a pair's matches) are buffered and written in small part files
``OUT.h5.parts/part-NNNNNN.h5``, each through a temporary name and an atomic rename, so ``kill -9`` at any
moment loses at most the unwritten buffer and never leaves a corrupt file. ``finalize`` merges the parts
(and any items already in ``OUT.h5``) into a new file that replaces ``OUT.h5`` atomically. A rerun reads
which items the final file and the parts already hold and skips them.

HDF5 never sees a failed write: it writes through :class:`SpillFile`, which keeps the bytes of a failed write
(a full disk) and of every later one in memory, so the library closes the file cleanly (HDF5 left with a
failed write crashes the process at exit). The writer then removes the half-written file and raises
:class:`~loc_pipeline.formats.io.DiskFullError` naming it; the parts already renamed stay, so a rerun resumes.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from .io import (DISK_FULL_ERRNOS, FormatError, check_provenance, config_hash, disk_full_error, list_h5_names,
                 open_h5, reporting_full_disk)

class H5Writer:
    """Resumable writer for one h5 output made with one ``config`` (stored as provenance attributes)."""

    def __init__(self, path: Path, config: dict, what: str, overwrite: bool = False,
                 flush_items: int | None = None, flush_seconds: float = 30.0, part_prefix: str = ""):
        """``part_prefix`` names this writer's parts ``part-PREFIX-NNNNNN.h5``: writers in several processes
        (the Ray executor's tasks) then add parts to one output without taking each other's names. Such a
        writer resumes from its own parts only (its driver has already left out what the output holds), so
        starting one costs the same however many parts the other tasks have written."""
        self.path = Path(path)
        self.part_prefix = f"{part_prefix}-" if part_prefix else ""
        self.parts_dir = self.path.with_name(self.path.name + ".parts")
        self.config = config
        self.what = what
        self.flush_items = flush_items or int(os.environ.get("LOC_PIPELINE_FLUSH_ITEMS", 64))
        self.flush_seconds = flush_seconds
        self._buffer: list[tuple[str, dict[str, np.ndarray], dict]] = []
        self.added = 0
        self._last_flush = time.monotonic()
        if overwrite:
            self.path.unlink(missing_ok=True)
            shutil.rmtree(self.parts_dir, ignore_errors=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.done: set[str] = set()
        if self.path.exists() and not self.part_prefix:
            check_provenance(self.path, config, what)
            self.done.update(list_h5_names(self.path))
        for part in self._parts():
            try:
                check_provenance(part, config, what)
                with open_h5(part) as f:
                    self.done.update(json.loads(f.attrs["names"]))
            except (FormatError, KeyError, OSError) as err:
                if "different config" in str(err):
                    raise FormatError(f"{self.parts_dir}: partial results of an interrupted run with another "
                                      f"config ({err}); use --overwrite") from err
                part.unlink()

    def _parts(self) -> list[Path]:
        pattern = f"part-{self.part_prefix}*.h5"
        return sorted(self.parts_dir.glob(pattern)) if self.parts_dir.exists() else []

    def add(self, name: str, datasets: dict[str, np.ndarray], attrs: dict[str, dict] | None = None) -> None:
        """Queue one item (``name`` may contain '/', giving nested groups as in hloc)."""
        self._buffer.append((name, {k: np.asarray(v) for k, v in datasets.items()}, attrs or {}))
        self.done.add(name)
        self.added += 1
        if len(self._buffer) >= self.flush_items or time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        """Write the buffered items as one new part file (temporary name, then atomic rename)."""
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        with reporting_full_disk(self.parts_dir / "part.h5"):
            self.parts_dir.mkdir(parents=True, exist_ok=True)
        index = len(self._parts())
        final = self.parts_dir / f"part-{self.part_prefix}{index:06d}.h5"
        while final.exists():
            index += 1
            final = self.parts_dir / f"part-{self.part_prefix}{index:06d}.h5"
        with h5_output(final.with_suffix(".h5.partial"), "w", final) as (f, sink):
            self._write_attrs(f)
            f.attrs["names"] = json.dumps([name for name, _, _ in self._buffer])
            for name, datasets, attrs in self._buffer:
                if sink.error is not None:
                    break
                group = f.require_group(name)
                for key, value in datasets.items():
                    dset = group.create_dataset(key, data=value)
                    for attr_key, attr_value in attrs.get(key, {}).items():
                        dset.attrs[attr_key] = attr_value
        self._buffer.clear()

    def _write_attrs(self, f: h5py.File) -> None:
        f.attrs["config"] = json.dumps(self.config, sort_keys=True)
        f.attrs["config_hash"] = config_hash(self.config)
        f.attrs["producer"] = "loc_pipeline"

    def finalize(self) -> Path:
        """Merge the parts into the final file (atomic replace) and remove them."""
        if self.part_prefix:
            raise RuntimeError(f"{self.path}: a writer with a part prefix only adds parts; a writer without one "
                               "merges them")
        self.flush()
        parts = self._parts()
        if not parts and self.path.exists():
            return self.path
        tmp = self.path.with_name(self.path.name + ".partial")
        resume = self.path.exists()
        with reporting_full_disk(self.path):
            try:
                if resume:
                    shutil.copyfile(self.path, tmp)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
        with h5_output(tmp, "a" if resume else "w", self.path) as (dst, sink):
            self._write_attrs(dst)
            for part in parts:
                if sink.error is not None:
                    break
                with h5py.File(part, "r") as src:
                    for name in json.loads(src.attrs["names"]):
                        if name in dst:
                            del dst[name]
                        parent, _, leaf = name.rpartition("/")
                        src.copy(src[name], dst.require_group(parent) if parent else dst, name=leaf)
        shutil.rmtree(self.parts_dir, ignore_errors=True)
        return self.path


class SpillFile:
    """A file for h5py's ``fileobj`` driver (seek, tell, read, write, truncate, flush) whose writes never fail.

    Writes go to the descriptor ``fd`` until one fails; from then on its bytes and those of every later write
    are kept in memory (reads see them) and ``error`` holds the failure. The caller stops adding data once
    ``error`` is set, so what stays in memory is at most the item being written and HDF5's closing metadata.
    """

    def __init__(self, fd: int):
        self.fd = fd
        self.pos = 0
        self.error: OSError | None = None
        self._spilled: list[tuple[int, bytes]] = []

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self.pos}.get(whence)
        self.pos = (self._end() if base is None else base) + offset
        return self.pos

    def tell(self) -> int:
        return self.pos

    def _end(self) -> int:
        return max([os.fstat(self.fd).st_size] + [start + len(data) for start, data in self._spilled])

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        data = os.pread(self.fd, len(view), self.pos)
        view[:len(data)] = data
        view[len(data):] = bytes(len(view) - len(data))
        end = self.pos + len(data)
        for start, chunk in self._spilled:
            lo, hi = max(start, self.pos), min(start + len(chunk), self.pos + len(view))
            if lo < hi:
                view[lo - self.pos:hi - self.pos] = chunk[lo - start:hi - start]
                end = max(end, hi)
        n = end - self.pos
        self.pos = end
        return n

    def read(self, size: int = -1) -> bytes:
        buffer = bytearray(max(self._end() - self.pos, 0) if size is None or size < 0 else size)
        return bytes(buffer[:self.readinto(buffer)])

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        done = 0
        if self.error is None:
            try:
                while done < len(view):
                    done += os.pwrite(self.fd, view[done:], self.pos + done)
            except OSError as err:
                self.error = err
        if done < len(view):
            self._spilled.append((self.pos + done, bytes(view[done:])))
        self.pos += len(view)
        return len(view)

    def truncate(self, size: int | None = None) -> int:
        size = self.pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
            except OSError as err:
                self.error = err
        return size

    def flush(self) -> None:
        """Nothing to do: every write is already a ``pwrite``; ``h5_output`` syncs the file at the end."""


@contextmanager
def h5_output(tmp: Path, mode: str, final: Path) -> Iterator[tuple[h5py.File, SpillFile]]:
    """An h5 file opened at ``tmp`` (``mode`` 'w' or 'a') through a :class:`SpillFile`; when the block ends it
    is closed, synced and renamed to ``final``. After a failed write the temporary file is removed and a
    DiskFullError naming ``final`` is raised (the OSError itself when it was not a full disk)."""
    flags = os.O_RDWR | os.O_CREAT | (os.O_TRUNC if mode == "w" else 0)
    with reporting_full_disk(final):
        fd = os.open(tmp, flags, 0o644)
    sink = SpillFile(fd)
    try:
        with h5py.File(sink, mode, libver="latest") as f:
            yield f, sink
        if sink.error is None:
            try:
                os.fsync(fd)
            except OSError as err:
                sink.error = err
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    written = os.fstat(fd).st_size
    os.close(fd)
    if sink.error is not None:
        tmp.unlink(missing_ok=True)
        if sink.error.errno in DISK_FULL_ERRNOS:
            raise disk_full_error(final, sink.error, written) from sink.error
        raise sink.error
    with reporting_full_disk(final):
        os.replace(tmp, final)
