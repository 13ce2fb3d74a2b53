"""Official weights against a real HTTP server on 127.0.0.1 laid out as raw.githubusercontent.com: a good file is
cached and loaded, a corrupt or truncated one refused and not cached, a 404 or a closed port named with the
local-file hint. Nothing leaves the loopback interface; the real GitHub URLs are not reached by any test."""
from __future__ import annotations

import dataclasses
import hashlib
import shutil
import socket
import subprocess
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import torch

import matchers
from matchers import weights_download as wd
from matchers.base import UserError
from matchers.nets import LeCoTNet
from matchers.presets import PRESETS
from matchers.pruner import MissingWeightsError, bundled_weights, resolve_weights

SHARED_NGRANSAC = Path(__file__).resolve().parents[1].parent / "shared" / "weights" / "ngransac"


class Handler(BaseHTTPRequestHandler):
    files: dict[str, bytes] = {}
    short_by: dict[str, int] = {}
    log: list[str] = []

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = self.path.lstrip("/")
        self.log.append(path)
        data = self.files.get(path)
        if data is None:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data[:len(data) - self.short_by.get(path, 0)])
        self.close_connection = True


@pytest.fixture
def server(tmp_path, monkeypatch):
    """A server on 127.0.0.1 as the weights mirror, and a fresh cache folder under ``tmp_path``."""
    Handler.files, Handler.short_by, Handler.log = {}, {}, []
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    monkeypatch.setenv(wd.BASE_URL_ENV, f"http://127.0.0.1:{httpd.server_address[1]}")
    monkeypatch.setenv(wd.CACHE_ENV, str(tmp_path / "cache"))
    yield Handler
    httpd.shutdown()
    httpd.server_close()


def git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def serve_as(monkeypatch, handler, name: str, served: bytes, expected: bytes | None = None) -> wd.OfficialFile:
    """Serve ``served`` at ``name``'s raw path, with the table entry's hashes made for ``expected``."""
    expected = served if expected is None else expected
    entry = dataclasses.replace(wd.OFFICIAL[name], blob_sha1=git_blob_sha1(expected),
                                sha256=hashlib.sha256(expected).hexdigest(), size=len(expected))
    monkeypatch.setitem(wd.OFFICIAL, name, entry)
    handler.files[f"{entry.repo}/{entry.commit}/{entry.path}"] = served
    return entry


def cache_files(tmp_path) -> list[str]:
    root = tmp_path / "cache"
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()) if root.exists() else []


def test_blob_sha1_is_git_hash_object(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"\x00weights\n" * 1000)
    data = path.read_bytes()
    assert wd.file_digests(path) == (9000, git_blob_sha1(data), hashlib.sha256(data).hexdigest())
    if shutil.which("git"):
        assert git_blob_sha1(data) == subprocess.run(["git", "hash-object", str(path)], capture_output=True, text=True,
                                      check=True).stdout.strip()


def test_official_lecot_downloads_once_into_the_cache_and_loads(server, tmp_path, monkeypatch):
    """Served: a LeCoT file without side channels, as the authors' (trained on every 1-NN match: lecot-paper)."""
    data = bundled_weights("lecot", "nn").read_bytes()
    serve_as(monkeypatch, server, "lecot/yfcc", data)
    path = resolve_weights("lecot", {"weights": "official"})
    assert path == tmp_path / "cache" / "weights" / "lecot" / "yfcc" / "model_best.pth"
    assert path.read_bytes() == data and len(server.log) == 1
    assert cache_files(tmp_path) == ["weights/lecot/yfcc/model_best.pth"]
    paper = {k: v for k, v in PRESETS["lecot-paper"].items() if k != "name"}
    model = matchers.get("lecot")({**paper, "weights": "official"})
    assert len(server.log) == 1 and model.weights_path == str(path)
    bundled = LeCoTNet.load_official(bundled_weights("lecot", "nn"))
    for key, value in bundled.state_dict().items():
        assert torch.equal(model.net.state_dict()[key], value), key


def test_a_corrupt_download_is_refused_and_not_cached(server, tmp_path, monkeypatch):
    good = b"official weights " * 4096
    bad = bytearray(good)
    bad[100] ^= 1
    entry = serve_as(monkeypatch, server, "lecot/yfcc", bytes(bad), expected=good)
    with pytest.raises(wd.WeightsDownloadError) as err:
        resolve_weights("lecot", {"weights": "official"})
    message = str(err.value)
    assert isinstance(err.value, UserError)
    assert entry.url() in message and entry.blob_sha1 in message and git_blob_sha1(bytes(bad)) in message
    assert "not cached" in message and "weights: /path/to/model_best.pth" in message
    assert cache_files(tmp_path) == []


def test_a_truncated_download_is_refused_and_not_cached(server, tmp_path, monkeypatch):
    entry = serve_as(monkeypatch, server, "ngransac-r1.00", b"x" * 5000)
    server.short_by[f"{entry.repo}/{entry.commit}/{entry.path}"] = 1000
    with pytest.raises(wd.WeightsDownloadError, match="cannot download") as err:
        resolve_weights("cne", {"weights": "ngransac-r1.00"})
    assert entry.url() in str(err.value)
    assert cache_files(tmp_path) == []


def test_a_cached_file_that_no_longer_verifies_is_downloaded_again(server, tmp_path, monkeypatch):
    data = b"weights" * 1000
    serve_as(monkeypatch, server, "ngransac-rs-r0.80", data)
    path = wd.official_weights("ngransac-rs-r0.80")
    assert wd.official_weights("ngransac-rs-r0.80") == path and len(server.log) == 1
    path.write_bytes(b"damaged")
    assert wd.official_weights("ngransac-rs-r0.80") == path and len(server.log) == 2
    assert path.read_bytes() == data


def test_not_found_names_the_url_and_the_local_file_hint(server, tmp_path):
    with pytest.raises(wd.WeightsDownloadError) as err:
        resolve_weights("lecot", {"weights": "official"})
    message = str(err.value)
    assert wd.OFFICIAL["lecot/yfcc"].url() in message and "404" in message
    assert "download it yourself and set weights: /path/to/model_best.pth" in message
    assert cache_files(tmp_path) == []


def closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_offline_names_the_url_and_the_local_file_hint(tmp_path, monkeypatch):
    port = closed_port()
    monkeypatch.setenv(wd.CACHE_ENV, str(tmp_path / "cache"))
    with pytest.raises(wd.WeightsDownloadError) as err:
        wd.official_weights("ngransac-r0.80", base_url=f"http://127.0.0.1:{port}/")
    message = str(err.value)
    assert f"http://127.0.0.1:{port}/vislearn/ngransac/{wd.OFFICIAL['ngransac-r0.80'].commit}/models/" \
           "weights_e2e_E_r0.80_.net" in message
    assert "set weights: /path/to/weights_e2e_E_r0.80_.net" in message
    assert cache_files(tmp_path) == []


def test_the_cli_check_refuses_before_any_stage_when_offline(tmp_path, monkeypatch):
    """``localize`` checks the matcher's weights before any stage: offline that is the download error."""
    from loc_pipeline.localize import check_weights
    monkeypatch.setenv(wd.CACHE_ENV, str(tmp_path / "cache"))
    port = closed_port()
    monkeypatch.setenv(wd.BASE_URL_ENV, f"http://127.0.0.1:{port}")
    with pytest.raises(UserError, match=rf"cannot download http://127\.0\.0\.1:{port}/.*--set matcher\.weights="):
        check_weights({"name": "lecot", "weights": "official"})


def test_the_cache_folder_defaults_under_the_home_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(wd.CACHE_ENV, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert wd.cache_dir() == tmp_path / ".cache" / "loc_pipeline" / "weights"
    monkeypatch.setenv(wd.CACHE_ENV, str(tmp_path / "c"))
    assert wd.cache_dir() == tmp_path / "c" / "weights"


def test_official_names_belong_to_their_network():
    with pytest.raises(MissingWeightsError, match="takes official"):
        resolve_weights("lecot", {"weights": "ngransac-r0.80"})
    with pytest.raises(MissingWeightsError, match="oanet takes no official name"):
        resolve_weights("oanet", {"weights": "official"})
    with pytest.raises(wd.WeightsDownloadError, match="known: lecot/yfcc"):
        wd.official_weights("lecot/sun3d")


@pytest.mark.skipif(not SHARED_NGRANSAC.is_dir(), reason="../shared/weights/ngransac not found")
@pytest.mark.parametrize("name", ["ngransac-r0.80", "ngransac-r1.00", "ngransac-rs-r0.80", "ngransac-rs-r1.00"])
def test_the_table_verifies_the_released_ngransac_files(server, name):
    """The table's own hashes against copies of the released files, served from 127.0.0.1."""
    entry = wd.OFFICIAL[name]
    server.files[f"{entry.repo}/{entry.commit}/{entry.path}"] = (SHARED_NGRANSAC / entry.filename).read_bytes()
    path = resolve_weights("cne", {"weights": name})
    assert path.name == entry.filename and wd.mismatch(path, entry) is None
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert len(state) == 172
