"""Download a dataset from its manifest: resumable (HTTP Range), checksum-verified, zip archives unpacked.

``python -m loc_pipeline.datasets.download aachen [--dest datasets/aachen] [--base-url URL]``

Each file goes to ``DEST/<path>.partial`` and is renamed when complete and verified; an interrupted run
resumes from the partial file. A file whose size or sha256 differs from the manifest is deleted and
refused. Zip archives are unpacked into DEST once (a ``.unpacked`` marker records it).
"""
from __future__ import annotations

import argparse
import hashlib
import http.client
import logging
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from matchers.base import UserError
from matchers.weights_download import opener

logger = logging.getLogger("loc_pipeline")

CHUNK = 1 << 20
RETRY_WAIT_S = 2.0


class DownloadError(UserError, RuntimeError):
    """A download that failed or a file that does not match its manifest; the message says which and why."""


@dataclass(frozen=True)
class Entry:
    """One file of a manifest: ``path`` relative to the base URL and to DEST; size/sha256 None when unknown."""

    path: str
    size: int | None = None
    sha256: str | None = None
    unpack: bool = False


AACHEN_BASE_URL = "https://data.ciirc.cvut.cz/public/projects/2020VisualLocalization/Aachen-Day-Night/"
_AACHEN_V10 = (
    Entry("3D-models/aachen_cvpr2018_db.nvm"),
    Entry("3D-models/database_intrinsics.txt"),
    Entry("queries/day_time_queries_with_intrinsics.txt"),
    Entry("queries/night_time_queries_with_intrinsics.txt"),
    Entry("images/database_and_query_images.zip", unpack=True),
)
MANIFESTS: dict[str, tuple[str, tuple[Entry, ...]]] = {
    "aachen": (AACHEN_BASE_URL, _AACHEN_V10),
    "aachen_v1.1": (AACHEN_BASE_URL, _AACHEN_V10 + (Entry("aachen_v1_1.zip", unpack=True),)),
}
DEFAULT_DEST = {"aachen": "datasets/aachen", "aachen_v1.1": "datasets/aachen_v1.1"}


def sha256sum(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def verify(path: Path, entry: Entry) -> None:
    """Raise DownloadError (and delete ``path``) if its size or sha256 differs from ``entry``."""
    size = path.stat().st_size
    problem = None
    if entry.size is not None and size != entry.size:
        problem = f"size {size} bytes, manifest says {entry.size}"
    elif entry.sha256 is not None:
        digest = sha256sum(path)
        if digest != entry.sha256.lower():
            problem = f"sha256 {digest}, manifest says {entry.sha256}"
    if problem:
        path.unlink(missing_ok=True)
        raise DownloadError(f"{entry.path}: checksum mismatch ({problem}); the file was deleted — rerun to "
                            "download it again, or check the mirror given with --base-url")


def fetch(url: str, dest: Path, entry: Entry, retries: int = 3, timeout: float = 60.0) -> Path:
    """Download ``url`` to ``dest`` (resuming ``dest.partial``), verify it against ``entry``; returns ``dest``."""
    dest = Path(dest)
    if dest.exists():
        verify(dest, entry)
        return dest
    partial = dest.with_name(dest.name + ".partial")
    dest.parent.mkdir(parents=True, exist_ok=True)
    url_opener = opener(url)
    attempt = 0
    while True:
        have = partial.stat().st_size if partial.exists() else 0
        request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
        try:
            with url_opener.open(request, timeout=timeout) as response:
                if have and response.status != 206:
                    logger.info("download: %s: server ignored the range request, starting again", url)
                    have = 0
                total = response.headers.get("Content-Length")
                total = have + int(total) if total is not None else None
                with open(partial, "ab" if have else "wb") as f:
                    while True:
                        block = response.read(CHUNK)
                        if not block:
                            break
                        f.write(block)
            size = partial.stat().st_size
            if total is not None and size < total:
                raise urllib.error.ContentTooShortError(f"got {size} of {total} bytes", None)
            break
        except urllib.error.HTTPError as err:
            if err.code == 416 and have and entry.size in (None, have):
                break
            raise DownloadError(f"{url}: HTTP {err.code} {err.reason}") from err
        except (urllib.error.URLError, http.client.HTTPException, OSError, ValueError) as err:
            attempt += 1
            if attempt > retries:
                kept = partial.stat().st_size if partial.exists() else 0
                raise DownloadError(f"{url}: download interrupted ({err}); {kept} bytes kept in {partial}, "
                                    "rerun to resume") from err
            logger.warning("download: %s: %s; retrying (%d/%d)", url, err, attempt, retries)
            time.sleep(min(RETRY_WAIT_S * attempt, 10 * RETRY_WAIT_S))
    verify(partial, entry)
    partial.replace(dest)
    return dest


def unpack(archive: Path, dest: Path) -> Path:
    """Extract a zip archive into ``dest`` once, refusing members that would land outside it."""
    archive, dest = Path(archive), Path(dest)
    marker = archive.with_name(archive.name + ".unpacked")
    if marker.exists():
        return dest
    try:
        with zipfile.ZipFile(archive) as z:
            root = dest.resolve()
            for member in z.infolist():
                target = (dest / member.filename).resolve()
                if root != target and root not in target.parents:
                    raise DownloadError(f"{archive}: member {member.filename!r} would be written outside {dest}")
            z.extractall(dest)
    except zipfile.BadZipFile as err:
        raise DownloadError(f"{archive}: not a valid zip archive ({err}); delete it and rerun") from err
    marker.write_text("")
    return dest


def download(name: str, dest: Path | None = None, base_url: str | None = None,
             manifest: Sequence[Entry] | None = None, retries: int = 3) -> list[Path]:
    """Fetch every file of dataset ``name`` (or of ``manifest``) into ``dest`` and unpack its archives."""
    if manifest is None:
        if name not in MANIFESTS:
            raise DownloadError(f"no download manifest for '{name}'; available: {', '.join(MANIFESTS)}")
        default_url, manifest = MANIFESTS[name]
        base_url = base_url or default_url
    if base_url is None:
        raise DownloadError("download: base_url is required with a custom manifest")
    dest = Path(dest or DEFAULT_DEST.get(name, f"datasets/{name}"))
    base_url = base_url if base_url.endswith("/") else base_url + "/"
    files = []
    for entry in manifest:
        url = urllib.parse.urljoin(base_url, urllib.parse.quote(entry.path))
        path = dest / entry.path
        if entry.unpack and path.with_name(path.name + ".unpacked").exists():
            files.append(path)
            continue
        logger.info("download: %s -> %s", url, path)
        fetch(url, path, entry, retries=retries)
        if entry.unpack:
            unpack(path, dest)
        files.append(path)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m loc_pipeline.datasets.download", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", choices=sorted(MANIFESTS))
    parser.add_argument("--dest", type=Path, help="destination folder (default: datasets/<name>)")
    parser.add_argument("--base-url", help="mirror to download from instead of the manifest's URL")
    parser.add_argument("--remove-archives", action="store_true", help="delete zip archives once unpacked")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        files = download(args.name, args.dest, args.base_url)
    except DownloadError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.remove_archives:
        for f in files:
            if f.suffix == ".zip" and f.with_name(f.name + ".unpacked").exists():
                f.unlink()
    dest = args.dest or DEFAULT_DEST.get(args.name)
    print(f"{args.name}: {len(files)} files in {dest}; run: python -m loc_pipeline.localize --dataset {args.name} "
          f"--data-dir {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
