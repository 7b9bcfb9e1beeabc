"""Data roots: the directories and ``s3://`` prefixes shards may be registered from.

Every path a caller hands the catalogue is resolved (symlinks and ``..`` on local disks, key
normalisation on S3) *before* it is compared with the roots, and nothing outside the roots is
opened or even tested for existence. ``data_roots=None`` means ``$CURATOR_DATA_ROOTS`` (through
:mod:`storage.settings`); when that is unset too, every path is allowed.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from storage import uri as _uri
from storage.errors import DataError, NotFoundError, SchemaError, ValueRangeError
from storage.settings import env_setting
from storage.shards import MAP_SUFFIX, TRACKS_SUFFIX

MAX_PATH_CHARS = 2000


def resolve_roots(data_roots: Iterable[str | Path] | None) -> list[Path | str] | None:
    """Data roots, local ones resolved to real Paths, ``s3://`` ones as normalised URI strings."""
    if data_roots is None:
        data_roots = env_setting("data_roots")  # os.pathsep-separated, s3:// URIs kept whole
        if not data_roots:
            return None
    roots: list[Path | str] = []
    for r in data_roots:
        n = _uri.normalize(r)
        roots.append(n if isinstance(n, str) else n.expanduser().resolve())
    return roots


def inside_roots(path: Path | str, roots: list[Path | str] | None) -> bool:
    """``path`` (a real local Path, or a normalised s3:// URI) is at or below one of ``roots`` of its kind."""
    if roots is None:
        return True
    if isinstance(path, str):
        return any(isinstance(r, str) and _uri.is_inside(path, r) for r in roots)
    return any(isinstance(r, Path) and (path == r or path.is_relative_to(r)) for r in roots)


def _check_path_text(text: str) -> None:
    if len(text) > MAX_PATH_CHARS:
        raise ValueRangeError(text[:80] + "...", "path is too long", "path")
    if "\x00" in text:
        raise ValueRangeError(repr(text), "path contains a NUL byte", "path")


def _outside(path: Path | str, real: Path | str, roots: list[Path | str] | None) -> DataError:
    return DataError(path, f"resolves to {real}, outside the data roots ({', '.join(map(str, roots or []))})",
                     "path")


def resolve_shard_path(path: str | Path, data_roots: Iterable[str | Path] | None = None) -> Path | str:
    """The real (symlink-free, absolute) tracks file of shard ``path``, or a DataError.

    Refuses: a path outside the data roots (after resolving symlinks and ``..``; no file outside the
    roots is opened or even tested for existence), a missing path, a directory, a map file, or any
    file that is not named ``*.tracks.parquet``. An ``s3://`` shard is checked the same way against
    the ``s3://`` roots, its key normalised first (``..`` applied); the result is then its URI.
    """
    roots = resolve_roots(data_roots)
    if _uri.is_remote(path):
        return _resolve_remote_shard(str(path), roots)
    raw = Path(_uri.normalize(path)).expanduser()
    _check_path_text(str(raw))
    real = raw.resolve()
    if not inside_roots(real, roots):
        raise _outside(raw, real, roots)
    if not real.exists():
        cand = Path(str(real) + TRACKS_SUFFIX)
        if not real.name.endswith(TRACKS_SUFFIX) and cand.exists():
            return resolve_shard_path(Path(str(raw) + TRACKS_SUFFIX), roots)
        raise NotFoundError(raw, "no such shard file")
    if real.is_dir():
        raise SchemaError(raw, "is a directory, not a shard (register a corpus directory with register_corpus)")
    if real.name.endswith(MAP_SUFFIX):
        raise SchemaError(raw, f"is a shard's map file; register its {TRACKS_SUFFIX} file")
    if not real.name.endswith(TRACKS_SUFFIX):
        raise SchemaError(raw, f"not a shard: expected a *{TRACKS_SUFFIX} file")
    return real


def _resolve_remote_shard(path: str, roots: list[Path | str] | None) -> str:
    _check_path_text(path)
    real = _uri.normalize(path)
    if not inside_roots(real, roots):
        raise _outside(path, real, roots)
    if not _uri.is_file(real):
        cand = real + TRACKS_SUFFIX
        if not real.endswith(TRACKS_SUFFIX) and _uri.is_file(cand):
            return cand
        if _uri.is_dir(real):
            raise SchemaError(path, "is a prefix (directory), not a shard (register a corpus with register_corpus)")
        raise NotFoundError(path, "no such shard object")
    if real.endswith(MAP_SUFFIX):
        raise SchemaError(path, f"is a shard's map file; register its {TRACKS_SUFFIX} object")
    if not real.endswith(TRACKS_SUFFIX):
        raise SchemaError(path, f"not a shard: expected a *{TRACKS_SUFFIX} object")
    return real


def resolve_corpus_path(corpus_dir: str | Path, data_roots: Iterable[str | Path] | None = None) -> Path | str:
    """The real location of a corpus directory (or ``s3://`` prefix) inside the data roots, or a DataError
    (outside the roots, missing, or a single file)."""
    roots = resolve_roots(data_roots)
    if _uri.is_remote(corpus_dir):
        real = _uri.normalize(corpus_dir)
        if not inside_roots(real, roots):
            raise DataError(corpus_dir, f"resolves to {real}, outside the data roots", "path")
        if not _uri.is_dir(real):
            if _uri.is_file(real):
                raise SchemaError(corpus_dir, "not a prefix (register a single shard with register_shard)")
            raise NotFoundError(corpus_dir, "no such corpus prefix")
        return real
    d = Path(_uri.normalize(corpus_dir)).expanduser()
    real = d.resolve()
    if not inside_roots(real, roots):
        raise DataError(d, f"resolves to {real}, outside the data roots", "path")
    if not real.exists():
        raise NotFoundError(d, "no such corpus directory")
    if not real.is_dir():
        raise SchemaError(d, "not a directory (register a single shard with register_shard)")
    return real


def registration_target(path: str | Path,
                        data_roots: Iterable[str | Path] | None = None) -> tuple[Path | str, bool]:
    """``(location, is_corpus)`` for a path given to register: the normalised location and whether it names
    a corpus (a directory, or an ``s3://`` prefix inside the roots) rather than one shard. Nothing outside
    the roots is probed on S3."""
    if _uri.is_remote(path):
        p = _uri.normalize(path)
        return p, inside_roots(p, resolve_roots(data_roots)) and not p.endswith(TRACKS_SUFFIX) and _uri.is_dir(p)
    p = Path(_uri.normalize(path)).expanduser()
    return p, p.is_dir()
