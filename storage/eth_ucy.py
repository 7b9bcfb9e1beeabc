"""ETH / UCY pedestrian trajectories (Social-GAN "datasets" split) -> one :class:`Scenario` per window.

File format: one row per (frame, pedestrian), whitespace/tab separated ``frame_id ped_id x y``
(world metres). Frame ids step by 10 (0.4 s, 2.5 Hz) and have gaps where nobody is present.

Windowing follows Social-GAN's ``TrajectoryDataset`` (sgan/data/trajectories.py):

* ``frames`` = the sorted *unique* frame ids of one file; a window is ``seq_len = obs_len + pred_len``
  consecutive entries of that list (stride ``skip``), found by index into the list, not by
  frame-id arithmetic -- so a window may straddle a gap in the recording, exactly as in Social-GAN.
* An agent present in all ``seq_len`` frames of the window is scored (``TrackCategory.SCORED``);
  every other agent seen in the window is context (``UNSCORED``, ``valid`` marks its frames).
* Windows with fewer than ``min_agents`` scored agents are dropped (``min_agents=0`` keeps every
  window, including context-only ones). ``min_agents=1`` (default)
  keeps every window with a fully present agent (test agent-windows: eth 364, hotel 1197,
  univ 24334, zara1 2356, zara2 5910); ``min_agents=2`` reproduces Social-GAN's own loader
  (``num_peds_considered > min_ped`` with ``min_ped=1``: eth 181, hotel 1053, univ 24334,
  zara1 2253, zara2 5833).

Rows are sorted by frame once per file, so each window is a contiguous slice of rows and is
scattered into ``[N, seq_len]`` arrays with numpy indexing only (univ test: ~1k windows, 24k
agent-windows in well under a second).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from storage.errors import CorruptFileError, DataError, EmptyInputError, NotFoundError, SchemaError
from storage.errors import ValueRangeError
from storage.scenario import AGENT_TYPE_CODE, AgentType, Scenario, TrackCategory
from storage.shards.rejects import IngestLog

__all__ = ["ETH_UCY_SAMPLE_RATE_HZ", "count_eth_ucy_windows", "iter_eth_ucy_scenarios",
           "list_eth_ucy_files", "read_eth_ucy_file"]

ETH_UCY_SAMPLE_RATE_HZ = 2.5
_PED = AGENT_TYPE_CODE[AgentType.PEDESTRIAN.value]


def list_eth_ucy_files(src: Path) -> list[Path]:
    """``src`` itself when it is a file, else the ``*.txt`` files directly inside it, sorted."""
    src = Path(src)
    if not src.exists():
        raise NotFoundError(src, "path does not exist")
    if src.is_file():
        return [src]
    files = sorted(p for p in src.iterdir() if p.suffix == ".txt" and p.is_file())
    if not files:
        raise EmptyInputError(src, "no .txt files in this folder")
    return files


def read_eth_ucy_file(path: Path) -> np.ndarray:
    """Parse one file into a float64 array [R, 4] of (frame_id, ped_id, x, y) rows.

    Blank lines are skipped. Errors name the file and the 1-based line number.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise CorruptFileError(path, f"not a text file ({e})") from None
    except OSError as e:
        raise NotFoundError(path, f"cannot read file: {e.strerror or e}") from None
    lines = text.splitlines()
    rows = [ln.split() for ln in lines]
    lineno = [i + 1 for i, r in enumerate(rows) if r]
    rows = [r for r in rows if r]
    if not rows:
        return np.zeros((0, 4), np.float64)
    widths = np.fromiter((len(r) for r in rows), np.int64, len(rows))
    if (widths != 4).any():
        i = int(np.flatnonzero(widths != 4)[0])
        raise SchemaError(path, f"line {lineno[i]}: expected 4 columns (frame_id ped_id x y), "
                                f"got {widths[i]}: {lines[lineno[i] - 1].strip()[:80]!r}", "columns")
    try:
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        for i, r in enumerate(rows):
            for j, tok in enumerate(r):
                try:
                    float(tok)
                except ValueError:
                    name = ("frame_id", "ped_id", "x", "y")[j]
                    raise SchemaError(path, f"line {lineno[i]}: non-numeric {name} {tok!r}", name) from None
        arr = np.array([[float(tok) for tok in r] for r in rows], dtype=np.float64)  # e.g. "1_0"
    finite = np.isfinite(arr)
    if not finite.all():
        i, j = (int(v[0]) for v in np.nonzero(~finite))
        name = ("frame_id", "ped_id", "x", "y")[j]
        raise ValueRangeError(path, f"line {lineno[i]}: NaN/inf {name} ({int((~finite).sum())} such values)",
                              name)
    return arr


def _ped_str(p: float) -> str:
    return str(int(p)) if float(p).is_integer() else repr(float(p))


class _File:
    """Rows of one file sorted by (frame, ped), with frame/ped codes and per-frame row offsets."""

    def __init__(self, path: Path, data: np.ndarray):
        self.path = path
        self.stem = path.stem
        frames, fi = np.unique(data[:, 0], return_inverse=True)
        peds, pi = np.unique(data[:, 1], return_inverse=True)
        order = np.lexsort((pi, fi))
        fi, pi, xy = fi[order], pi[order], data[order, 2:4]
        key = fi.astype(np.int64) * len(peds) + pi
        dup = np.flatnonzero(np.diff(key) == 0)
        if dup.size:
            k = order[dup[0]]
            raise ValueRangeError(path, f"{dup.size} duplicated (frame_id, ped_id) row(s), first: frame "
                                        f"{data[k, 0]:g} ped {data[k, 1]:g}", "frame_id,ped_id")
        self.frames, self.peds = frames, peds
        self.fi, self.pi, self.xy = fi.astype(np.int64), pi.astype(np.int64), xy
        self.frame_start = np.searchsorted(self.fi, np.arange(len(frames) + 1))  # [F + 1]

    def window_starts(self, seq_len: int, skip: int) -> np.ndarray:
        return np.arange(0, max(len(self.frames) - seq_len + 1, 0), skip)

    def full_counts(self, seq_len: int, skip: int) -> np.ndarray:
        """Number of agents present in all seq_len frames, per window start.

        Runs of consecutive frame indices per agent: a run of length L >= seq_len starting at
        frame index a covers the windows starting at a .. a + L - seq_len (difference array),
        so this is O(rows + frames) with no dense [frames, agents] matrix.
        """
        starts = self.window_starts(seq_len, skip)
        if not starts.size:
            return np.zeros(0, np.int64)
        order = np.lexsort((self.fi, self.pi))
        fi, pi = self.fi[order], self.pi[order]
        brk = np.flatnonzero((np.diff(pi) != 0) | (np.diff(fi) != 1)) + 1
        run_lo = np.concatenate([[0], brk])
        run_len = np.diff(np.concatenate([run_lo, [len(fi)]]))
        keep = run_len >= seq_len
        a = fi[run_lo[keep]]
        b = a + run_len[keep] - seq_len + 1  # exclusive
        diff = np.zeros(len(self.frames) + 1, np.int64)
        np.add.at(diff, a, 1)
        np.add.at(diff, b, -1)
        return np.cumsum(diff)[starts]

    def window(self, s: int, seq_len: int, obs_len: int) -> Scenario:
        lo, hi = self.frame_start[s], self.frame_start[s + seq_len]
        ped_codes, inv = np.unique(self.pi[lo:hi], return_inverse=True)
        t = self.fi[lo:hi] - s
        n = len(ped_codes)
        pos = np.zeros((n, seq_len, 2), np.float64)
        valid = np.zeros((n, seq_len), bool)
        pos[inv, t] = self.xy[lo:hi]
        valid[inv, t] = True
        full = valid.all(axis=1)
        category = np.where(full, TrackCategory.SCORED, TrackCategory.UNSCORED).astype(np.int8)
        start_frame = int(round(self.frames[s]))
        return Scenario(
            scenario_id=f"{self.stem}-{start_frame:06d}",
            track_ids=np.array([_ped_str(p) for p in self.peds[ped_codes]], dtype=object),
            agent_type=np.full(n, _PED, np.int8),
            category=category,
            positions=pos,
            valid=valid,
            num_observed=obs_len,
            sample_rate_hz=ETH_UCY_SAMPLE_RATE_HZ,
            headings=None,
            velocities=None,
            map=None,
            source=f"eth-ucy/{self.stem}",
            behaviour=None,
        )


def _check_args(obs_len: int, pred_len: int, min_agents: int, skip: int) -> int:
    if obs_len < 1 or pred_len < 0 or skip < 1 or min_agents < 0:
        raise ValueError(f"need obs_len >= 1, pred_len >= 0, skip >= 1, min_agents >= 0; got "
                         f"{obs_len=}, {pred_len=}, {skip=}, {min_agents=}")
    return obs_len + pred_len


def iter_eth_ucy_scenarios(
    src: Path, obs_len: int = 8, pred_len: int = 12, min_agents: int = 1, skip: int = 1,
    log: IngestLog | None = None,
) -> Iterator[Scenario]:
    """Stream one Scenario per kept window, file by file (sorted), window start ascending.

    ``src`` is a ``.txt`` file or a folder of them. Raises EmptyInputError (at call time) for a
    folder without .txt files, and (during iteration) when no file yields a single kept window.
    With ``log`` (quarantine), a file that does not parse is recorded in ``log.rejects`` and
    skipped (and so is a window that fails validation); without, the first problem raises.
    """
    seq_len = _check_args(obs_len, pred_len, min_agents, skip)
    files = list_eth_ucy_files(src)
    return _iter(Path(src), files, seq_len, obs_len, min_agents, skip, log)


def _open(path: Path, log: IngestLog | None) -> "_File | None":
    try:
        data = read_eth_ucy_file(path)
        return _File(path, data) if len(data) else None
    except DataError as e:
        if log is None:
            raise
        log.reject(e)
        return None


def _iter(src: Path, files: list[Path], seq_len: int, obs_len: int, min_agents: int,
          skip: int, log: IngestLog | None) -> Iterator[Scenario]:
    yielded = 0
    for path in files:
        f = _open(path, log)
        if f is None:
            continue
        counts = f.full_counts(seq_len, skip)
        starts = f.window_starts(seq_len, skip)
        for s in starts[counts >= min_agents]:
            scn = f.window(int(s), seq_len, obs_len)
            try:
                scn.validate(where=f"{path} (window at frame {f.frames[s]:g})")
            except DataError as e:
                if log is None:
                    raise
                log.reject(e, scenario=scn.scenario_id)
                continue
            yield scn
            yielded += 1
    if not yielded:
        raise EmptyInputError(src, f"no window of {seq_len} consecutive frames with >= {min_agents} "
                                   f"fully present agent(s)")


def count_eth_ucy_windows(
    src: Path, obs_len: int = 8, pred_len: int = 12, min_agents: int = 1, skip: int = 1
) -> tuple[int, int]:
    """(windows, scored agent-windows) that :func:`iter_eth_ucy_scenarios` would yield, without
    building Scenario objects."""
    seq_len = _check_args(obs_len, pred_len, min_agents, skip)
    n_win = n_agent = 0
    for path in list_eth_ucy_files(src):
        data = read_eth_ucy_file(path)
        if not len(data):
            continue
        counts = _File(path, data).full_counts(seq_len, skip)
        kept = counts[counts >= min_agents]
        n_win += int(kept.size)
        n_agent += int(kept.sum())
    return n_win, n_agent

