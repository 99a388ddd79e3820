"""Download official sequence archives: resumable HTTP range requests, size + integrity
verification, extraction to cache_root()/datasets/<name>. One clear line when offline.

Checksums: the dataset owners do not publish sha256 sums for these archives, and none can be
obtained offline, so `CatalogueEntry.expected_sha256/expected_bytes` are None. Verification is
therefore: (1) the byte count equals the server's Content-Length / Content-Range total,
(2) the archive's own integrity (zip: CRC of every member via `testzip`; tar: every header
readable) and an ASL `mav0/` folder inside, (3) trust-on-first-use sha256: the digest computed
on the first successful download is stored in `<archive>.sha256`; any later download of the
same archive must match it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tarfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

from adaptslam.paths import atomic_write_text, cache_root
from sequences.catalogue import CatalogueEntry, get_entry
from sequences.loader import download_dir

CHUNK = 1 << 20


class DownloadError(ValueError):
    """Download/verification failed (message is one line naming the URL or file)."""


def _total_from_headers(resp: object, have: int) -> int | None:
    headers = getattr(resp, "headers", {})
    cr = headers.get("Content-Range")
    if cr and "/" in cr and not cr.endswith("/*"):
        return int(cr.rsplit("/", 1)[1])
    cl = headers.get("Content-Length")
    if cl is None:
        return None
    return int(cl) + (have if getattr(resp, "status", 200) == 206 else 0)


def fetch(url: str, part: Path, timeout_s: float = 20.0, progress: bool = True) -> int:
    """Download `url` into `part`, resuming from its current size; returns the total bytes."""
    part.parent.mkdir(parents=True, exist_ok=True)
    have = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url, headers={"User-Agent": "adaptslam-testbed/0.1"})
    if have:
        req.add_header("Range", f"bytes={have}-")
    try:
        resp = urllib.request.urlopen(req, timeout=timeout_s)
    except urllib.error.HTTPError as e:
        if e.code == 416 and have:      # range not satisfiable: already complete
            return have
        raise DownloadError(f"cannot download {url}: HTTP {e.code} {e.reason}") from None
    except (TimeoutError, urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise DownloadError(
            f"cannot download {url}: {reason} — no network access to the dataset host? "
            f"(partial data, if any, is kept in {part} and resumed next time)"
        ) from None
    with resp:
        resumed = getattr(resp, "status", 200) == 206
        if have and not resumed:
            have = 0    # server ignored the range: start over
        total = _total_from_headers(resp, have)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=have, unit="B", unit_scale=True, desc=part.name)
        try:
            with part.open("ab" if resumed else "wb") as f:
                while True:
                    try:
                        chunk = resp.read(CHUNK)
                    except (TimeoutError, OSError) as e:
                        raise DownloadError(f"download of {url} interrupted: {e}; run again to "
                                            f"resume from {part}") from None
                    if not chunk:
                        break
                    f.write(chunk)
                    if bar:
                        bar.update(len(chunk))
        finally:
            if bar:
                bar.close()
    size = part.stat().st_size
    if total is not None and size != total:
        raise DownloadError(f"{part}: got {size} bytes, server announced {total}; run again "
                            "to resume")
    return size


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_archive(path: Path) -> None:
    """Archive integrity (zip CRCs / tar headers) and presence of an ASL `mav0/` folder."""
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
                if bad is not None:
                    raise DownloadError(f"{path}: corrupt member {bad} (CRC mismatch)")
                names = z.namelist()
        else:
            with tarfile.open(path) as t:
                names = [m.name for m in t]
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as e:
        raise DownloadError(f"{path}: not a readable zip/tar archive: {e}") from None
    if not any(n.startswith("mav0/") or "/mav0/" in n for n in names):
        raise DownloadError(f"{path}: archive has no mav0/ folder (not ASL layout)")


def check_sha256(entry: CatalogueEntry, archive: Path) -> str:
    """Compare with the official sum (if known) or the trust-on-first-use sidecar."""
    digest = sha256_of(archive)
    sidecar = archive.with_name(archive.name + ".sha256")
    expected = entry.expected_sha256
    source = "catalogue"
    if expected is None and sidecar.is_file():
        expected = sidecar.read_text().split()[0]
        source = str(sidecar)
    if expected is not None and digest != expected:
        raise DownloadError(f"{archive}: sha256 {digest} differs from {expected} ({source})")
    if not sidecar.is_file():
        atomic_write_text(sidecar, f"{digest}  {archive.name}\n# computed on first download "
                          "(trust on first use); not an official checksum\n")
    return digest


def extract(archive: Path, target: Path) -> Path:
    """Extract into a temp folder, then move the folder containing mav0/ to `target`."""
    tmp = target.parent / f".{target.name}.extract-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                for n in z.namelist():
                    if n.startswith("/") or ".." in Path(n).parts:
                        raise DownloadError(f"{archive}: unsafe member path {n!r}")
                z.extractall(tmp)
        else:
            with tarfile.open(archive) as t:
                t.extractall(tmp, filter="data")
        mav0 = next((p for p in [tmp / "mav0", *sorted(tmp.glob("*/mav0"))] if p.is_dir()), None)
        if mav0 is None:
            raise DownloadError(f"{archive}: extracted archive has no mav0/ folder")
        if target.exists():
            shutil.rmtree(target)
        os.replace(mav0.parent, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def download_sequence(name: str, timeout_s: float = 20.0, keep_archive: bool = False,
                      progress: bool = True, url: str | None = None) -> Path:
    """Fetch, verify and extract catalogue sequence `name`; returns the ASL folder.

    `url` overrides the official URL (a mirror serving the same archive)."""
    entry = get_entry(name)
    if entry.url is None or entry.archive is None:
        raise DownloadError(f"{entry.name} ships with the shared data ({entry.shared_copy}); "
                            "nothing to download")
    target = download_dir(entry.name)
    if (target / "mav0").is_dir():
        return target
    archive = cache_root() / "downloads" / entry.archive
    if not archive.is_file():
        part = archive.with_name(archive.name + ".part")
        size = fetch(url or entry.url, part, timeout_s=timeout_s, progress=progress)
        if entry.expected_bytes is not None and size != entry.expected_bytes:
            raise DownloadError(f"{part}: {size} bytes, catalogue expects {entry.expected_bytes}")
        verify_archive(part)
        os.replace(part, archive)
    else:
        verify_archive(archive)
    check_sha256(entry, archive)
    extract(archive, target)
    if not keep_archive:
        archive.unlink()
    return target
