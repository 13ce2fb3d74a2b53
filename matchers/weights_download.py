"""The authors' released weights, downloaded once into a user cache and verified by their git blob SHA-1.

``weights: official`` (LeCoT) and ``weights: ngransac-r0.80`` and its siblings (CNe) name files of the authors'
GitHub repositories at a fixed commit (:data:`OFFICIAL`). The first use downloads the raw file to a temporary
file in the cache folder, verifies it (git blob SHA-1, and the size and sha256 where known) and renames it into
place; a download that does not verify is deleted and refused, never cached. A cached file is verified again
before use (once per process while its size, times and inode stay the same), and one that no longer verifies is
deleted and downloaded again.

- Cache folder: ``$LOC_PIPELINE_CACHE/weights`` when ``LOC_PIPELINE_CACHE`` is set, else
  ``~/.cache/loc_pipeline/weights``; a file lives at ``<cache>/<name>/<file name>``.
- Mirror: ``$LOC_PIPELINE_WEIGHTS_URL`` (or ``base_url``) replaces ``https://raw.githubusercontent.com``, with
  the same layout ``<base>/<owner>/<repo>/<commit>/<path>``.
- Offline: download the file yourself and set ``weights`` to its path; the error names the URL.
"""
from __future__ import annotations

import functools
import hashlib
import http.client
import logging
import os
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .base import UserError

logger = logging.getLogger("matchers")

CACHE_ENV = "LOC_PIPELINE_CACHE"
BASE_URL_ENV = "LOC_PIPELINE_WEIGHTS_URL"
LOCAL_DIR_ENV = "LOC_PIPELINE_WEIGHTS"
"""A folder holding released files under their own names (an offline machine's copies): looked in first, each file
verified by its hashes like a download."""
RAW_URL = "https://raw.githubusercontent.com"
CHUNK = 1 << 20
TIMEOUT_S = 60.0


class WeightsDownloadError(UserError, RuntimeError):
    """Official weights that could not be downloaded, or a file that does not match its recorded hashes."""


@dataclass(frozen=True)
class OfficialFile:
    """One released file: ``path`` in GitHub repository ``repo`` at ``commit``, and what verifies it."""

    repo: str
    commit: str
    path: str
    blob_sha1: str
    sha256: str | None = None
    size: int | None = None
    licence: str = ""

    @property
    def filename(self) -> str:
        return self.path.rsplit("/", 1)[-1]

    def url(self, base_url: str | None = None) -> str:
        """The raw file's URL under ``base_url``, ``$LOC_PIPELINE_WEIGHTS_URL`` or raw.githubusercontent.com."""
        base = (base_url or os.environ.get(BASE_URL_ENV) or RAW_URL).rstrip("/")
        return f"{base}/{self.repo}/{self.commit}/{urllib.parse.quote(self.path)}"


_LECOT_REPO = "Dailuanyuan2024/LeCoT-Revisiting-Network-Architecture-for-Two-View-Correspondence-Pruning"
_LECOT_LICENCE = ("the repository has no licence file at this commit: the authors' terms apply; the file is "
                  "downloaded for your own use and not redistributed by this project")
_NGRANSAC_REPO = "vislearn/ngransac"
_NGRANSAC_COMMIT = "866530a287c0a788822ce147f609e9f93841a1bb"
_NGRANSAC_LICENCE = ("BSD 3-Clause (the repository's LICENSE, Visual Learning Lab 2019): name it wherever the "
                     "weights are used or redistributed")
_NGRANSAC_SIZE = 1664881


def _ngransac(tag: str, blob_sha1: str, sha256: str) -> OfficialFile:
    return OfficialFile(_NGRANSAC_REPO, _NGRANSAC_COMMIT, f"models/weights_e2e_E_{tag}_.net", blob_sha1, sha256,
                        _NGRANSAC_SIZE, _NGRANSAC_LICENCE)


OFFICIAL: dict[str, OfficialFile] = {
    "lecot/yfcc": OfficialFile(_LECOT_REPO, "7ac1a50ba3b76e8d88c77428c24792cd99c85bc8", "model/yfcc/model_best.pth",
                               "d4094a4d798c0ff4b03ef47a36f1bec68c22f889", licence=_LECOT_LICENCE),
    "ngransac-r0.80": _ngransac("r0.80", "734ef6db2d01352e6c9c8eeb70cf0ebe8a2997ce",
                                "3c74759e7abbd2e5e18d8367d00329167330c60129a95a45ab278ce2b2f31e96"),
    "ngransac-r1.00": _ngransac("r1.00", "331e02107f6d5ac4611dec11c49a786fa2272717",
                                "5f2f65f0cf97398a492a0096db33de4de2a1ffc36832639fa4064781e6f9ac2e"),
    "ngransac-rs-r0.80": _ngransac("rs_r0.80", "677d8d80ab87fc33aad2ec33751c20762ba32912",
                                   "da46e8e641704880493cee245deb85183e0b3e015a90d1cb796130d1e272ec3f"),
    "ngransac-rs-r1.00": _ngransac("rs_r1.00", "4540731bf6fd89d21e986c2916515cb3a510b63a",
                                   "2f88014a8e0e8583b045136292bbd220a3601c847473f7c0ba425719b122d29b"),
}
"""The released files by name: LeCoT's YFCC100M model (``model/yfcc/model_best.pth``, a plain git blob: the
repository has no ``.gitattributes``, so no Git LFS, and the blob SHA-1 is the content's) and NG-RANSAC's four
essential-matrix networks (SIFT / RootSIFT ``rs``, ratio filter 0.80 / none ``r1.00``)."""


def cache_dir() -> Path:
    """The weights cache: ``$LOC_PIPELINE_CACHE/weights``, else ``~/.cache/loc_pipeline/weights``."""
    root = os.environ.get(CACHE_ENV)
    return Path(root).expanduser() / "weights" if root else Path.home() / ".cache" / "loc_pipeline" / "weights"


def file_digests(path: Path) -> tuple[int, str, str]:
    """(size, git blob SHA-1, sha256) of ``path`` in one read; the blob SHA-1 is ``git hash-object``'s."""
    size = path.stat().st_size
    blob, sha256 = hashlib.sha1(b"blob %d\0" % size), hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            blob.update(block)
            sha256.update(block)
    return size, blob.hexdigest(), sha256.hexdigest()


@functools.lru_cache(maxsize=32)
def _cached_digests(path: str, size: int, mtime_ns: int, ctime_ns: int, inode: int) -> tuple[int, str, str]:
    return file_digests(Path(path))


def mismatch(path: Path, entry: OfficialFile) -> str | None:
    """What in ``path`` differs from ``entry``'s blob SHA-1, size or sha256 (got, expected); None if all match."""
    st = path.stat()
    size, blob, sha256 = _cached_digests(str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    if blob != entry.blob_sha1:
        return f"git blob SHA-1 {blob} ({size} bytes), expected {entry.blob_sha1}"
    if entry.size is not None and size != entry.size:
        return f"size {size} bytes, expected {entry.size}"
    if entry.sha256 is not None and sha256 != entry.sha256:
        return f"sha256 {sha256}, expected {entry.sha256}"
    return None


def opener(url: str) -> urllib.request.OpenerDirector:
    """The URL opener for ``url``: the environment's proxies, except for the local host (a test or mirror server
    on 127.0.0.1 is reached directly); the weights and the dataset downloads both open URLs through it."""
    host = urllib.parse.urlsplit(url).hostname or ""
    if host in ("127.0.0.1", "localhost", "::1"):
        return urllib.request.build_opener(urllib.request.ProxyHandler({}))
    return urllib.request.build_opener()


def _local_hint(entry: OfficialFile) -> str:
    local = f"/path/to/{entry.filename}"
    return f"download it yourself and set weights: {local} (on the command line --set matcher.weights={local})"


def _transfer(url: str, tmp: Path, desc: str, timeout: float) -> None:
    """Write the body of ``url`` to ``tmp``, refusing one shorter than its Content-Length."""
    with opener(url).open(url, timeout=timeout) as response, open(tmp, "wb") as f:
        total = response.headers.get("Content-Length")
        total = int(total) if total is not None else None
        with tqdm(total=total, unit="B", unit_scale=True, desc=desc, disable=None, leave=False) as bar:
            for block in iter(lambda: response.read(CHUNK), b""):
                f.write(block)
                bar.update(len(block))
    got = tmp.stat().st_size
    if total is not None and got < total:
        raise urllib.error.ContentTooShortError(f"got {got} of {total} bytes", None)


def download(name: str, entry: OfficialFile, dest: Path, base_url: str | None = None,
             timeout: float = TIMEOUT_S) -> Path:
    """Download ``entry`` to ``dest`` through a temporary file beside it, verified before the rename."""
    url = entry.url(base_url)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{entry.filename}.", suffix=".partial")
    except OSError as err:
        raise WeightsDownloadError(f"{name}: cannot write to the weights cache {dest.parent} ({err}); set "
                                   f"{CACHE_ENV} to a writable folder, or {_local_hint(entry)}") from err
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        logger.info("weights: downloading %s (%s) to %s", name, url, dest)
        try:
            _transfer(url, tmp, name, timeout)
        except (urllib.error.URLError, http.client.HTTPException, OSError, ValueError) as err:
            raise WeightsDownloadError(f"{name}: cannot download {url} ({err}); {_local_hint(entry)}") from err
        problem = mismatch(tmp, entry)
        if problem:
            raise WeightsDownloadError(f"{name}: the download from {url} does not verify: {problem}; it was "
                                       f"deleted, not cached. Check the mirror ({BASE_URL_ENV}), or "
                                       f"{_local_hint(entry)}")
        tmp.chmod(0o644)
        tmp.replace(dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def official_weights(name: str, base_url: str | None = None, cache: Path | None = None) -> Path:
    """The verified local file of official weights ``name`` (:data:`OFFICIAL`): from ``$LOC_PIPELINE_WEIGHTS`` when
    it holds the file, else the cache, downloaded on first use."""
    if name not in OFFICIAL:
        raise WeightsDownloadError(f"no official weights named {name!r}; known: {', '.join(OFFICIAL)}")
    entry = OFFICIAL[name]
    local = os.environ.get(LOCAL_DIR_ENV)
    if local and (Path(local) / entry.filename).is_file():
        problem = mismatch(Path(local) / entry.filename, entry)
        if problem is not None:
            raise WeightsDownloadError(f"{Path(local) / entry.filename} (in ${LOCAL_DIR_ENV}) is not the released "
                                       f"{name}: {problem}")
        return Path(local) / entry.filename
    dest = Path(cache) if cache is not None else cache_dir()
    dest = dest / name / entry.filename
    if dest.exists():
        problem = mismatch(dest, entry)
        if problem is None:
            return dest
        logger.warning("weights: cached %s does not verify (%s); downloading it again", dest, problem)
        dest.unlink()
    return download(name, entry, dest, base_url)
