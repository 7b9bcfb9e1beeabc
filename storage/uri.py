"""Locations of shards and score files: local paths, ``file://`` URIs and ``s3://bucket/key`` URIs.

The one place that turns a location into a ``(pyarrow.fs.FileSystem, path)`` pair, so the rest of
the storage layer reads and writes object storage and local disks the same way.

* A *location* is a local path (``str`` / :class:`~pathlib.Path`), a ``file://`` URI, or an
  ``s3://bucket/key`` URI. :func:`normalize` gives its canonical form: a :class:`~pathlib.Path`
  for local locations (not resolved: symlink checks stay with the caller), the URI string for
  remote ones (key normalised: repeated ``/`` and ``.`` collapsed, ``..`` applied, and refused when
  it would climb above the bucket). ``Path("s3://b/k")`` collapses to ``s3:/b/k``; that form is
  accepted too, so code that wraps settings in ``Path`` keeps working.
* S3 is configured from the standard environment: ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``,
  ``AWS_SESSION_TOKEN``, ``AWS_REGION`` (or ``AWS_DEFAULT_REGION``; default ``us-east-1``) and an
  endpoint override for S3-compatible servers (MinIO, Ceph, moto): ``CURATOR_S3_ENDPOINT``, else
  ``AWS_ENDPOINT_URL_S3``, else ``AWS_ENDPOINT_URL`` (``http://host:port`` or ``host:port``).
  Without keys in the environment the AWS SDK's own chain (config files, instance profile) applies.
  One :class:`pyarrow.fs.S3FileSystem` is cached per (endpoint, credentials, region, process).
* Writes are atomic. Locally: a temp file in the same directory, fsync, rename. On S3 an object
  becomes visible only when its upload completes, so a whole-object upload is the commit: objects
  up to :data:`SINGLE_PUT_BYTES` go up in one PUT; larger ones are uploaded under a temporary key
  and copied into place (a server-side copy is atomic too), so an upload that dies half-way never
  leaves a partial object under the final name.
"""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
import re
import tempfile
import threading
import uuid
from collections.abc import Iterable
from pathlib import Path
from urllib.parse import unquote, urlparse

import pyarrow as pa
import pyarrow.fs as pafs

from storage.errors import DataError, NotFoundError, ValueRangeError
from storage.settings import env_setting, split_roots  # noqa: F401 (split_roots: re-exported, it lived here)

Location = str | os.PathLike
AWS_ENDPOINT_ENVS = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")  # after Settings.s3_endpoint
DEFAULT_REGION = "us-east-1"
SINGLE_PUT_BYTES = 5 << 20  # below Arrow's multipart threshold: one PutObject on close
CHUNK = 1 << 20
REMOTE_CHUNK = 8 << 20  # one ranged GET per read on S3
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_BUCKET = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.\-_]{0,254}$")


# --------------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------------
def _text(loc: Location) -> str:
    s = os.fspath(loc)
    if not isinstance(s, str):
        s = s.decode()
    return s


def scheme(loc: Location) -> str:
    """``"s3"``, ``"file"`` or ``""`` (a plain local path)."""
    s = _text(loc)
    m = _SCHEME.match(s)
    if not m:
        return ""
    sch = m.group(1).lower()
    if sch in ("s3", "file") and s[m.end():].startswith("/"):
        return sch
    if s[m.end():].startswith("//") and len(sch) > 1:
        raise ValueRangeError(s[:80], f"unsupported URI scheme {sch!r} (local paths, file:// and s3:// only)",
                              "path")
    return ""  # "name:with:colons" or "C:\\..." is a local path


def is_remote(loc: Location) -> bool:
    return scheme(loc) == "s3"


def _split_s3(s: str) -> tuple[str, str]:
    """``s3://bucket/key`` (or the ``s3:/bucket/key`` that Path makes of it) -> (bucket, normalised key)."""
    if "\x00" in s:
        raise ValueRangeError(repr(s), "location contains a NUL byte", "path")
    rest = re.sub(r"^[sS]3:/+", "", s)
    bucket, _, key = rest.partition("/")
    if not _BUCKET.match(bucket):
        raise ValueRangeError(s[:80], f"{bucket!r} is not an S3 bucket name", "path")
    parts: list[str] = []
    for seg in key.split("/"):
        if seg in ("", "."):
            continue
        if seg == "..":
            if not parts:
                raise ValueRangeError(s[:80], "key climbs above the bucket ('..')", "path")
            parts.pop()
        else:
            parts.append(seg)
    return bucket, "/".join(parts)


class RemotePath(str):
    """A normalised ``s3://bucket/key`` URI. A plain ``str`` (so everything that takes a URI takes it)
    that also joins like a Path (``root / "run=1"``, ``.name``, ``.parent``), so code written for
    Path roots keeps working when the root is remote."""

    __slots__ = ()

    def __truediv__(self, other: str) -> "RemotePath":
        return normalize(f"{self}/{os.fspath(other)}")  # type: ignore[return-value]

    @property
    def name(self) -> str:
        return posixpath.basename(_split_s3(self)[1])

    @property
    def parent(self) -> "RemotePath":
        bucket, key = _split_s3(self)
        return normalize(f"s3://{bucket}/{posixpath.dirname(key)}")  # type: ignore[return-value]


def normalize(loc: Location) -> Path | RemotePath:
    """The canonical form of a location: Path for local ones, ``s3://bucket/key`` for remote ones."""
    s = _text(loc)
    sch = scheme(s)
    if sch == "s3":
        bucket, key = _split_s3(s)
        return RemotePath(f"s3://{bucket}/{key}" if key else f"s3://{bucket}")
    if sch == "file":
        p = urlparse(s if s.startswith("file://") else "file://" + s[len("file:"):])
        if p.netloc not in ("", "localhost"):
            raise ValueRangeError(s[:80], f"file URI names host {p.netloc!r}; only local files", "path")
        return Path(unquote(p.path))
    return loc if isinstance(loc, Path) else Path(s)


def to_uri(loc: Location) -> str:
    """A URI for the catalogue: ``file://`` of the absolute path for local files, the URI otherwise."""
    n = normalize(loc)
    return str(n) if isinstance(n, str) else Path(os.path.abspath(n)).as_uri()


def from_uri(uri: str) -> Path | RemotePath:
    """The location a catalogue URI names (the inverse of :func:`to_uri`): ``file://`` -> local Path,
    ``s3://`` -> the normalised URI; anything else (legacy rows holding plain paths) -> Path."""
    if is_remote(uri):
        return normalize(uri)
    p = urlparse(uri)
    return Path(unquote(p.path)) if p.scheme == "file" else Path(uri)


# --------------------------------------------------------------------------------------------
# file systems
# --------------------------------------------------------------------------------------------
_FS_CACHE: dict[tuple, pafs.S3FileSystem] = {}
_FS_LOCK = threading.Lock()
_LOCAL = pafs.LocalFileSystem()


def s3_endpoint() -> str | None:
    """``CURATOR_S3_ENDPOINT`` (through :mod:`storage.settings`), else the AWS endpoint variables."""
    endpoint = env_setting("s3_endpoint")
    if endpoint:
        return endpoint
    for name in AWS_ENDPOINT_ENVS:
        v = os.environ.get(name)
        if v:
            return v
    return None


def s3_filesystem() -> pafs.S3FileSystem:
    """The S3 file system configured from the environment (cached per endpoint and credentials)."""
    endpoint = s3_endpoint()
    access = os.environ.get("AWS_ACCESS_KEY_ID")
    secret = os.environ.get("AWS_SECRET_ACCESS_KEY")
    token = os.environ.get("AWS_SESSION_TOKEN")
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or DEFAULT_REGION
    digest = hashlib.sha256(f"{access}\0{secret}\0{token}".encode()).hexdigest()
    key = (endpoint, digest, region, os.getpid())  # a forked child builds its own client
    with _FS_LOCK:
        fs = _FS_CACHE.get(key)
        if fs is not None:
            return fs
        kw: dict = {"region": region}
        if access and secret:
            kw.update(access_key=access, secret_key=secret, session_token=token or None)
        if endpoint:
            u = urlparse(endpoint if "://" in endpoint else f"http://{endpoint}")
            if u.scheme not in ("http", "https") or not u.netloc:
                raise ValueRangeError(endpoint, "S3 endpoint must look like http(s)://host:port", "endpoint")
            kw.update(endpoint_override=u.netloc, scheme=u.scheme)
        fs = pafs.S3FileSystem(allow_delayed_open=True, **kw)  # small objects: one PutObject on close
        _FS_CACHE[key] = fs
        return fs


def filesystem(loc: Location) -> tuple[pafs.FileSystem, str]:
    """``(file system, path inside it)`` for a location."""
    n = normalize(loc)
    if isinstance(n, str):
        bucket, key = _split_s3(n)
        return s3_filesystem(), f"{bucket}/{key}" if key else bucket
    return _LOCAL, os.path.abspath(n)


def _info(loc: Location) -> pafs.FileInfo:
    fs, p = filesystem(loc)
    try:
        return fs.get_file_info(p)
    except OSError as e:
        raise DataError(str(loc), f"cannot reach storage ({e})") from None


# --------------------------------------------------------------------------------------------
# path arithmetic (remote locations stay strings, local ones Paths)
# --------------------------------------------------------------------------------------------
def join(loc: Location, *names: str) -> Path | RemotePath:
    n = normalize(loc)
    if isinstance(n, str):
        return normalize("/".join([n, *names]))
    return n.joinpath(*names)


def name(loc: Location) -> str:
    return normalize(loc).name


def parent(loc: Location) -> Path | RemotePath:
    return normalize(loc).parent


def is_inside(loc: Location, root: Location) -> bool:
    """``loc`` is ``root`` or below it (segment-wise; both normalised; local paths as given)."""
    a, b = normalize(loc), normalize(root)
    if isinstance(a, str) != isinstance(b, str):
        return False
    if isinstance(a, Path):
        return a == b or a.is_relative_to(b)
    return a == b or a.startswith(b.rstrip("/") + "/")


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
def exists(loc: Location) -> bool:
    if not is_remote(loc):
        return Path(normalize(loc)).exists()
    return _info(loc).type != pafs.FileType.NotFound


def is_file(loc: Location) -> bool:
    if not is_remote(loc):
        return Path(normalize(loc)).is_file()
    return _info(loc).type == pafs.FileType.File


def is_dir(loc: Location) -> bool:
    if not is_remote(loc):
        return Path(normalize(loc)).is_dir()
    return _info(loc).type == pafs.FileType.Directory


def size(loc: Location) -> int:
    if not is_remote(loc):
        return Path(normalize(loc)).stat().st_size
    info = _info(loc)
    if info.type != pafs.FileType.File:
        raise NotFoundError(str(loc), "no such object")
    return int(info.size)


def open_input(loc: Location) -> pa.NativeFile:
    """A random-access file (what ``pq.ParquetFile`` takes) for a location."""
    fs, p = filesystem(loc)
    try:
        return fs.open_input_file(p)
    except FileNotFoundError:
        raise NotFoundError(str(loc), "no such file or object") from None


def read_bytes(loc: Location) -> bytes:
    if not is_remote(loc):
        return Path(normalize(loc)).read_bytes()
    fs, p = filesystem(loc)
    try:
        with fs.open_input_stream(p) as fh:
            return fh.read()
    except FileNotFoundError:
        raise NotFoundError(str(loc), "no such object") from None


def sha256_file(loc: Location, chunk: int = CHUNK) -> str:
    h = hashlib.sha256()
    if not is_remote(loc):
        with open(normalize(loc), "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
        return h.hexdigest()
    fs, p = filesystem(loc)
    try:
        with fs.open_input_stream(p) as fh:
            while block := fh.read(max(chunk, REMOTE_CHUNK)):
                h.update(block)
    except FileNotFoundError:
        raise NotFoundError(str(loc), "no such object") from None
    return h.hexdigest()


def list_dir(loc: Location) -> list[tuple[str, int | None, bool]]:
    """Direct children of a directory / key prefix as sorted ``(name, size, is_file)`` (size None for
    sub-directories); empty when it does not exist."""
    fs, p = filesystem(loc)
    sel = pafs.FileSelector(p, recursive=False, allow_not_found=True)
    try:
        infos = fs.get_file_info(sel)
    except NotADirectoryError:
        return []
    except OSError as e:
        if not is_remote(loc):
            return []
        raise DataError(str(loc), f"cannot list ({e})") from None
    out = [(i.base_name, int(i.size) if i.type == pafs.FileType.File else None, i.type == pafs.FileType.File)
           for i in infos]
    return sorted(out)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def atomic_write_bytes(path: Location, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temp file + fsync + rename locally, one object upload on S3."""
    if is_remote(path):
        _put(path, [data], len(data))
        return
    path = Path(normalize(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def json_safe(obj):
    """``obj`` with numpy scalars as Python numbers, non-finite floats as None, keys and paths as str
    (what ``json.dumps`` needs from reports full of numpy values and NaN)."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: Location, obj: object) -> None:
    """``obj`` as indented, key-sorted JSON (one trailing newline), written with :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def put_file(local: str | Path, dest: Location) -> None:
    """Upload (or, for a local ``dest``, atomically copy) the local file ``local`` to ``dest``."""
    n = os.path.getsize(local)
    if not is_remote(dest):
        with open(local, "rb") as fh:
            atomic_write_bytes(dest, fh.read())
        return

    def chunks():
        with open(local, "rb") as fh:
            while block := fh.read(CHUNK):
                yield block

    _put(dest, chunks(), n)


def _put(dest: Location, chunks: Iterable[bytes], nbytes: int) -> None:
    fs, p = filesystem(dest)
    if nbytes <= SINGLE_PUT_BYTES:
        data = b"".join(chunks)
        try:
            # buffered until close, then one PutObject: the object appears whole or not at all
            with fs.open_output_stream(p) as out:
                out.write(data)
        except OSError as e:
            raise DataError(str(dest), f"upload failed ({e})") from None
        return
    tmp = f"{posixpath.dirname(p)}/.{posixpath.basename(p)}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with fs.open_output_stream(tmp) as out:  # multipart: a failure may complete a partial *temp* object
            for block in chunks:
                out.write(block)
        fs.copy_file(tmp, p)  # server-side copy: atomic
    except OSError as e:
        raise DataError(str(dest), f"upload failed ({e})") from None
    finally:
        try:
            fs.delete_file(tmp)
        except OSError:
            pass
