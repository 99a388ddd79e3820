"""Downloader: the real offline failure (one line, fast), resumable range download from a real
loopback HTTP server, archive verification, trust-on-first-use sha256, extraction."""

from __future__ import annotations

import http.server
import socket
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from adaptslam.paths import shared_root
from sequences import load_sequence
from sequences.catalogue import get_entry
from sequences.download import DownloadError, download_sequence, fetch, verify_archive


def _host_resolves(host: str) -> bool:
    try:
        socket.getaddrinfo(host, 80)
    except OSError:
        return False
    return True


def test_offline_download_fails_fast_with_one_line(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    url = get_entry("V101").url
    assert url is not None
    if _host_resolves(url.split("/")[2]):
        pytest.skip("the dataset host resolves here: offline path not testable without a download")
    monkeypatch.setenv("ADAPTSLAM_CACHE", str(tmp_path))
    t0 = time.monotonic()
    with pytest.raises(DownloadError) as e:
        download_sequence("V101", timeout_s=3, progress=False)
    assert time.monotonic() - t0 < 10
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"cannot download {url}") and "no network" in msg
    assert not (tmp_path / "datasets" / "V101").exists()


class _RangeHandler(http.server.BaseHTTPRequestHandler):
    """Serves one file with HTTP Range support (like the dataset servers)."""

    data = b""
    ranges_seen: list[str] = []  # noqa: RUF012

    def do_GET(self) -> None:
        rng = self.headers.get("Range")
        body, status = self.data, 200
        if rng:
            self.ranges_seen.append(rng)
            start = int(rng.split("=")[1].split("-")[0])
            body, status = self.data[start:], 206
            self.send_response(status)
            n = len(self.data)
            self.send_header("Content-Range", f"bytes {start}-{n - 1}/{n}")
        else:
            self.send_response(status)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, bytes]]:
    """A loopback HTTP server serving a small real ASL zip (4 euroc-micro frames)."""
    src = shared_root() / "datasets" / "euroc-micro" / "mav0"
    archive = tmp_path / "mini.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for cam in ("cam0", "cam1"):
            lines = (src / cam / "data.csv").read_text().splitlines()[:5]
            z.writestr(f"mav0/{cam}/data.csv", "\n".join(lines) + "\n")
            z.write(src / cam / "sensor.yaml", f"mav0/{cam}/sensor.yaml")
            for line in lines[1:]:
                name = line.split(",")[1]
                z.write(src / cam / "data" / name, f"mav0/{cam}/data/{name}")
        imu = (src / "imu0" / "data.csv").read_text().splitlines()[:100]
        z.writestr("mav0/imu0/data.csv", "\n".join(imu) + "\n")
        z.write(src / "imu0" / "sensor.yaml", "mav0/imu0/sensor.yaml")
    _RangeHandler.data = archive.read_bytes()
    _RangeHandler.ranges_seen = []
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _RangeHandler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/V1_01_easy.zip", _RangeHandler.data
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_resume_verify_extract(server: tuple[str, bytes], tmp_path: Path,
                               monkeypatch: pytest.MonkeyPatch) -> None:
    url, data = server
    cache = tmp_path / "cache"
    monkeypatch.setenv("ADAPTSLAM_CACHE", str(cache))
    part = cache / "downloads" / "V1_01_easy.zip.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(data[: len(data) // 3])          # an interrupted earlier download
    root = download_sequence("V101", url=url, progress=False)
    assert _RangeHandler.ranges_seen == [f"bytes={len(data) // 3}-"]   # resumed, not restarted
    seq = load_sequence("V101")
    assert seq.root == root and len(seq) == 4
    sidecar = cache / "downloads" / "V1_01_easy.zip.sha256"
    assert "not an official checksum" in sidecar.read_text()
    assert not part.exists() and not (cache / "downloads" / "V1_01_easy.zip").exists()


def test_corrupt_archive_and_checksum_mismatch(server: tuple[str, bytes], tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    url, data = server
    part = tmp_path / "x.zip.part"
    fetch(url, part, timeout_s=5, progress=False)
    assert part.read_bytes() == data
    verify_archive(part)
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF                        # flip a byte inside a member
    part.write_bytes(bytes(bad))
    with pytest.raises(DownloadError, match=r"corrupt member|not a readable"):
        verify_archive(part)
    # a later download that differs from the first one's recorded sha256 is refused
    cache = tmp_path / "cache"
    monkeypatch.setenv("ADAPTSLAM_CACHE", str(cache))
    (cache / "downloads").mkdir(parents=True)
    (cache / "downloads" / "V1_01_easy.zip.sha256").write_text("0" * 64 + "  V1_01_easy.zip\n")
    with pytest.raises(DownloadError, match=r"sha256 .* differs"):
        download_sequence("V101", url=url, progress=False)
    assert not (cache / "datasets" / "V101").exists()
