"""Shards where a cluster keeps them: `--shards` as a URL as well as a path.

http:// and https:// are read with the standard library (urllib): the manifest and the indexes whole, the shards
streamed by webdataset through `open_url` (registered here as its opener of http and https), which resumes a
dropped connection with a Range request from the byte it had reached, at most RETRIES times, then fails naming
the URL. file:// URLs are local paths. s3:// and gs:// go through fsspec where its backend is installed (s3fs,
gcsfs: the optional extra `remote`); otherwise the error names the package to install. Nothing is copied whole
to disk: a shard is read once, as it streams.

Locations are str URLs or Paths; `join` puts a manifest's relative names under its folder either way. Only the
URL a user gives to --shards (and the names its manifest lists beside it) is ever opened: no model, dataset or
other download happens here or anywhere in the project.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import time
import urllib.error
import urllib.parse
import urllib.request
from http.client import HTTPException
from pathlib import Path

wds_gopen = importlib.import_module("webdataset.gopen")   # the module: the package's `gopen` is its function

SCHEMES = ("http", "https", "file", "s3", "gs")
RETRIES = 3          # reopenings of a dropped connection (each from the byte reached), then the read fails
TIMEOUT_S = 30.0     # seconds without a byte before a connection counts as dropped
BACKOFF_S = 0.5      # wait before the first retry, doubled for each further one
FSSPEC_BACKENDS = {"s3": "s3fs", "gs": "gcsfs"}
_DROPPED = (HTTPException, OSError)   # OSError: URLError, ConnectionError and TimeoutError are its kinds


class RemoteError(OSError):
    """A remote location that cannot be read: the message names the URL."""


def is_url(spec) -> bool:
    """Whether spec is a URL of one of SCHEMES (a str; a Path never is)."""
    return isinstance(spec, str) and urllib.parse.urlsplit(spec).scheme in SCHEMES


def local_path(url: str) -> Path:
    """The path of a file:// URL."""
    return Path(urllib.request.url2pathname(urllib.parse.urlsplit(url).path))


def join(base, rel: str):
    """rel (a manifest's relative name) in the folder base: a URL under a URL, a Path under a Path."""
    if not is_url(base):
        return Path(base) / rel
    return urllib.parse.urljoin(base if base.endswith("/") else base + "/", urllib.parse.quote(rel))


def parent(location):
    """The folder of a location (its URL ending in "/", or its Path's parent)."""
    if not is_url(location):
        return Path(location).parent
    return urllib.parse.urljoin(location, ".")


def _fsspec(url: str):
    scheme = urllib.parse.urlsplit(url).scheme
    try:
        import fsspec
        return fsspec.open(url, "rb").open()
    except ImportError as err:
        raise RemoteError(f"{url}: reading {scheme}:// needs fsspec and {FSSPEC_BACKENDS[scheme]} "
                          f"(pip install 'stereocal[remote]'): {err}") from None
    except (OSError, ValueError) as err:
        raise RemoteError(f"{url}: {err}") from None


def _request(url: str, start: int = 0, method: str = "GET", end: int | None = None):
    """An open HTTP response from byte `start` (to byte `end`, inclusive, when given), retried RETRIES times;
    RemoteError naming the URL."""
    headers = {"Range": f"bytes={start}-{'' if end is None else end}"} if start or end is not None else {}
    for attempt in range(RETRIES + 1):
        try:
            # the user's --shards URL (or a name its manifest lists): never a model or dataset download
            response = urllib.request.urlopen(urllib.request.Request(url, headers=headers, method=method),
                                              timeout=TIMEOUT_S)
            if start and response.status != 206:   # (a first-bytes request answered whole is fine: read less)
                raise RemoteError(f"{url}: the server ignores Range requests: cannot resume at byte {start}")
            return response
        except urllib.error.HTTPError as err:   # the server answered: not a dropped connection
            raise RemoteError(f"{url}: HTTP {err.code} {err.reason}") from None
        except RemoteError:
            raise
        except _DROPPED as err:
            if attempt == RETRIES:
                raise RemoteError(f"{url}: {getattr(err, 'reason', None) or err} (after {RETRIES} retries)") from None
            time.sleep(BACKOFF_S * 2 ** attempt)


class ResumingReader(io.RawIOBase):
    """A URL's bytes (to byte `end`, inclusive, when given) as a stream; a connection that drops is reopened at
    the byte reached (RETRIES times)."""

    def __init__(self, url: str, end: int | None = None):
        super().__init__()
        self.url, self.end, self.offset, self.retries = url, end, 0, 0
        self.response = _request(url, end=end)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        while True:
            try:
                n = self.response.readinto(buffer)
                expected = self.response.length   # None once everything the response promised was read
                if n == 0 and expected:           # closed before its Content-Length: dropped
                    raise ConnectionError(f"closed {expected} bytes early")
                self.offset += n
                return n
            except _DROPPED as err:
                self.retries += 1
                if self.retries > RETRIES:
                    raise RemoteError(f"{self.url}: dropped at byte {self.offset} ({err}; after {RETRIES} "
                                      "retries)") from None
                self.response.close()
                time.sleep(BACKOFF_S * 2 ** (self.retries - 1))
                self.response = _request(self.url, self.offset, end=self.end)

    def close(self) -> None:
        if not self.closed:
            self.response.close()
        super().close()


def open_stream(location):
    """A binary stream of a location (URL or Path)."""
    if not is_url(location):
        return open(location, "rb")
    scheme = urllib.parse.urlsplit(location).scheme
    if scheme == "file":
        return open(local_path(location), "rb")
    if scheme in FSSPEC_BACKENDS:
        return _fsspec(location)
    return io.BufferedReader(ResumingReader(location), buffer_size=1 << 20)


def read_bytes(location) -> bytes:
    """A location's whole content (a manifest, an index)."""
    with open_stream(location) as stream:
        return stream.read()


def head_bytes(location, n: int) -> bytes:
    """The first n bytes of a location (a tar's first header): a Range request over HTTP."""
    if is_url(location) and urllib.parse.urlsplit(location).scheme in ("http", "https"):
        with io.BufferedReader(ResumingReader(location, end=n - 1)) as stream:
            return stream.read(n)
    with open_stream(location) as stream:
        return stream.read(n)


def size(location) -> int | None:
    """A location's size in bytes (HEAD over HTTP), or None where it does not exist (404, no such file)."""
    if not is_url(location) or urllib.parse.urlsplit(location).scheme == "file":
        path = local_path(location) if is_url(location) else Path(location)
        return path.stat().st_size if path.is_file() else None
    if urllib.parse.urlsplit(location).scheme in FSSPEC_BACKENDS:
        with _fsspec(location) as stream:
            return stream.size
    try:
        with _request(location, method="HEAD") as response:
            length = response.headers.get("Content-Length")
    except RemoteError as err:
        if "HTTP 404" in str(err):
            return None
        raise
    return int(length) if length is not None else None


def sha256(location) -> str:
    """The sha256 of a location's bytes, streamed."""
    digest = hashlib.sha256()
    with open_stream(location) as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def open_url(url: str, mode: str = "rb", bufsize: int = 8192, **_):
    """webdataset's opener of http(s):// shards (gopen_schemes): a resuming stream instead of a curl pipe."""
    return open_stream(url)


for _scheme in ("http", "https", "file", "s3", "gs"):
    wds_gopen.gopen_schemes[_scheme] = open_url
