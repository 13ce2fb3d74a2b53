"""Crash-safe, resumable writing of hloc-layout h5 files.

(``LOC_PIPELINE_FLUSH_ITEMS`` overrides how many items a part holds; the crash tests make parts small.)

Items (an image's features, a pair's matches) are buffered and written in small part files
``OUT.h5.parts/part-NNNNNN.h5``, each through a temporary name and an atomic rename, so ``kill -9`` at any
moment loses at most the unwritten buffer and never leaves a corrupt file. ``finalize`` merges the parts
(and any items already in ``OUT.h5``) into a new file that replaces ``OUT.h5`` atomically. A rerun reads
which items the final file and the parts already hold and skips them.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import h5py
import numpy as np

from .io import FormatError, check_provenance, config_hash, list_h5_names, open_h5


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
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        index = len(self._parts())
        final = self.parts_dir / f"part-{self.part_prefix}{index:06d}.h5"
        while final.exists():
            index += 1
            final = self.parts_dir / f"part-{self.part_prefix}{index:06d}.h5"
        tmp = final.with_suffix(".h5.partial")
        with h5py.File(tmp, "w", libver="latest") as f:
            self._write_attrs(f)
            f.attrs["names"] = json.dumps([name for name, _, _ in self._buffer])
            for name, datasets, attrs in self._buffer:
                group = f.require_group(name)
                for key, value in datasets.items():
                    dset = group.create_dataset(key, data=value)
                    for attr_key, attr_value in attrs.get(key, {}).items():
                        dset.attrs[attr_key] = attr_value
        _fsync(tmp)
        os.replace(tmp, final)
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
        if self.path.exists():
            shutil.copyfile(self.path, tmp)
        else:
            tmp.unlink(missing_ok=True)
        with h5py.File(tmp, "a", libver="latest") as dst:
            self._write_attrs(dst)
            for part in parts:
                with h5py.File(part, "r") as src:
                    for name in json.loads(src.attrs["names"]):
                        if name in dst:
                            del dst[name]
                        parent, _, leaf = name.rpartition("/")
                        src.copy(src[name], dst.require_group(parent) if parent else dst, name=leaf)
        _fsync(tmp)
        os.replace(tmp, self.path)
        shutil.rmtree(self.parts_dir, ignore_errors=True)
        return self.path


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
