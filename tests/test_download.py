"""Downloader against a local HTTP server on 127.0.0.1 (Range support, a dropped connection): checksum
refusal, resume of a partial file, unpacking; nothing leaves the loopback interface."""
from __future__ import annotations

import hashlib
import io
import threading
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from loc_pipeline.datasets import download as dl


def make_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("images_upright/db/a.txt", "hello")
        z.writestr("images_upright/query/day/b.txt", "world" * 1000)
    return buf.getvalue()


class Handler(BaseHTTPRequestHandler):
    files: dict[str, bytes] = {}
    drop_after: dict[str, int] = {}
    log: list[tuple[str, str | None]] = []

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = self.path.lstrip("/")
        data = self.files.get(path)
        self.log.append((path, self.headers.get("Range")))
        if data is None:
            self.send_error(404)
            return
        start = 0
        rng = self.headers.get("Range")
        if rng:
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(data):
                self.send_response(416)
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        cut = self.drop_after.pop(path, None)
        self.wfile.write(body if cut is None else body[:cut])
        if cut is not None:
            self.wfile.flush()
            self.close_connection = True


@pytest.fixture
def server():
    Handler.files, Handler.drop_after, Handler.log = {}, {}, []
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)  # quick shutdown
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/", Handler
    httpd.shutdown()
    httpd.server_close()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_download_verify_and_unpack(server, tmp_path):
    url, handler = server
    archive = make_zip()
    handler.files = {"data/images.zip": archive, "queries/list.txt": b"query/day/b.txt\n"}
    manifest = [dl.Entry("queries/list.txt", size=16, sha256=sha(b"query/day/b.txt\n")),
                dl.Entry("data/images.zip", size=len(archive), sha256=sha(archive), unpack=True)]
    files = dl.download("tiny", tmp_path, url, manifest)
    assert [f.relative_to(tmp_path).as_posix() for f in files] == ["queries/list.txt", "data/images.zip"]
    assert (tmp_path / "images_upright/db/a.txt").read_text() == "hello"
    assert (tmp_path / "images_upright/query/day/b.txt").read_text() == "world" * 1000
    assert not list(tmp_path.rglob("*.partial"))
    handler.log.clear()
    dl.download("tiny", tmp_path, url, manifest)
    assert handler.log == [], "a second run must not download again"


def test_checksum_mismatch_refused(server, tmp_path):
    url, handler = server
    handler.files = {"f.bin": b"tampered content"}
    entry = dl.Entry("f.bin", sha256=sha(b"the real content"))
    with pytest.raises(dl.DownloadError, match=r"f\.bin: checksum mismatch \(sha256 .*manifest says"):
        dl.download("tiny", tmp_path, url, [entry])
    assert not (tmp_path / "f.bin").exists() and not (tmp_path / "f.bin.partial").exists()
    with pytest.raises(dl.DownloadError, match="size 16 bytes, manifest says 99"):
        dl.download("tiny", tmp_path, url, [dl.Entry("f.bin", size=99)])


def test_resume_after_interrupted_download(server, tmp_path):
    url, handler = server
    data = bytes(range(256)) * 64
    handler.files = {"big.bin": data}
    handler.drop_after = {"big.bin": 5000}
    entry = dl.Entry("big.bin", size=len(data), sha256=sha(data))
    with pytest.raises(dl.DownloadError, match="interrupted.*rerun to resume"):
        dl.download("tiny", tmp_path, url, [entry], retries=0)
    partial = tmp_path / "big.bin.partial"
    assert partial.stat().st_size == 5000
    dl.download("tiny", tmp_path, url, [entry], retries=0)
    assert (tmp_path / "big.bin").read_bytes() == data
    assert handler.log[-1] == ("big.bin", "bytes=5000-")


def test_retry_resumes_within_one_call(server, tmp_path, monkeypatch):
    monkeypatch.setattr(dl, "RETRY_WAIT_S", 0.0)
    url, handler = server
    data = b"x" * 10000
    handler.files = {"f.bin": data}
    handler.drop_after = {"f.bin": 3000}
    dl.download("tiny", tmp_path, url, [dl.Entry("f.bin", sha256=sha(data))], retries=1)
    assert (tmp_path / "f.bin").read_bytes() == data
    assert [r for _, r in handler.log] == [None, "bytes=3000-"]


def test_zip_outside_dest_refused(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("../evil.txt", "x")
    (tmp_path / "a.zip").write_bytes(buf.getvalue())
    with pytest.raises(dl.DownloadError, match="outside"):
        dl.unpack(tmp_path / "a.zip", tmp_path / "dest")


def test_unknown_dataset_and_manifest():
    with pytest.raises(dl.DownloadError, match="no download manifest for 'nope'"):
        dl.download("nope", Path("/nonexistent"))
    assert "images/database_and_query_images.zip" in [e.path for e in dl.MANIFESTS["aachen"][1]]
    assert "aachen_v1_1.zip" in [e.path for e in dl.MANIFESTS["aachen_v1.1"][1]]
