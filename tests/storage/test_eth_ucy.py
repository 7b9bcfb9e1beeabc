"""ETH/UCY reader: Social-GAN window counts on the real test scenes, a hand-made file, bad inputs."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from storage.errors import EmptyInputError, NotFoundError, SchemaError, ValueRangeError
from storage.eth_ucy import count_eth_ucy_windows, iter_eth_ucy_scenarios, read_eth_ucy_file
from storage.scenario import AGENT_TYPE_CODE, TrackCategory

# scored agent-windows on <scene>/test (../shared/data/README.md, ../shared/REFERENCE.md section 4)
COUNTS = {
    1: {"eth": 364, "hotel": 1197, "univ": 24334, "zara1": 2356, "zara2": 5910},
    2: {"eth": 181, "hotel": 1053, "univ": 24334, "zara1": 2253, "zara2": 5833},
}
CASES = [(m, scene, n) for m, d in COUNTS.items() for scene, n in d.items()]


@pytest.mark.parametrize("min_agents,scene,expected", CASES, ids=[f"{s}-min{m}" for m, s, _ in CASES])
def test_real_counts(eth_ucy_dir: Path, min_agents: int, scene: str, expected: int):
    src = eth_ucy_dir / scene / "test"
    scored = 0
    n_windows = 0
    for s in iter_eth_ucy_scenarios(src, min_agents=min_agents):
        k = int(s.scored_mask.sum())
        assert k >= min_agents
        scored += k
        n_windows += 1
    assert scored == expected
    assert count_eth_ucy_windows(src, min_agents=min_agents) == (n_windows, expected)


def test_real_counts_are_fast(eth_ucy_dir: Path):
    t0 = time.perf_counter()
    total = sum(count_eth_ucy_windows(eth_ucy_dir / s / "test")[1] for s in COUNTS[1])
    assert total == sum(COUNTS[1].values())
    assert time.perf_counter() - t0 < 5.0


def test_real_window_contents(eth_ucy_dir: Path):
    path = eth_ucy_dir / "zara1" / "test" / "crowds_zara01.txt"
    data = np.loadtxt(path)
    frames = np.unique(data[:, 0])
    s = next(iter_eth_ucy_scenarios(path))
    start = int(s.scenario_id.rsplit("-", 1)[1])
    assert s.scenario_id.startswith("crowds_zara01-") and start in frames
    assert s.source == "eth-ucy/crowds_zara01"
    assert s.num_steps == 20 and s.num_observed == 8 and s.sample_rate_hz == 2.5
    assert s.headings is None and s.velocities is None and s.map is None and s.behaviour is None
    assert (s.agent_type == AGENT_TYPE_CODE["pedestrian"]).all()
    win = frames[np.searchsorted(frames, start) : np.searchsorted(frames, start) + 20]
    for i, tid in enumerate(s.track_ids):
        rows = data[(data[:, 1] == float(tid)) & np.isin(data[:, 0], win)]
        ti = np.searchsorted(win, rows[:, 0])
        assert np.array_equal(np.flatnonzero(s.valid[i]), ti)
        assert np.array_equal(s.positions[i, ti], rows[:, 2:4])
        want = TrackCategory.SCORED if len(rows) == 20 else TrackCategory.UNSCORED
        assert s.category[i] == want


# -- hand-made file ---------------------------------------------------------------------------------
# obs_len=2, pred_len=1 -> seq_len=3. Unique frames: 0 10 20 30 100 110 (gap 30 -> 100), so the
# windows (by index into the unique-frame list, stride 1) are
#   w0 = [0, 10, 20]     ped1 full, ped5 full; ped2 (10,20), ped3 (20)       -> 2 scored, 2 context
#   w1 = [10, 20, 30]    ped1 full; ped2 (10,20), ped3 (20,30), ped5 (10,20) -> 1 scored, 3 context
#   w2 = [20, 30, 100]   ped3 full (across the gap, as Social-GAN does);
#                        ped1 (20,30), ped2 (20), ped4 (100), ped5 (20)      -> 1 scored, 4 context
#   w3 = [30, 100, 110]  ped1 (30), ped3 (30,100), ped4 (100,110)            -> 0 scored, 3 context
# min_agents=0: 4 windows / 4 scored;  1: w0 w1 w2 = 3 / 4;  2: w0 = 1 / 2;  3: none.
# skip=2 (min_agents=1): w0, w2 = 2 windows / 3 scored. Frame-id arithmetic would NOT count ped3 in w2.
TINY = """\
0\t1\t0.0\t0.0
0\t5\t5.0\t5.0
10\t1\t1.0\t0.0
10   2   2.0 2.0
10\t5\t5.0\t6.0

20\t1\t2.0\t0.0
20\t2\t2.5\t2.5
20\t3\t3.0\t3.0
20\t5\t5.0\t7.0
30\t1\t3.0\t0.0
30\t3\t3.5\t3.5
100.0\t3.0\t4.0\t4.0
100\t4\t-1.0\t-1.0
110\t4\t-2.0\t-2.0
"""


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.txt"
    p.write_text(TINY)
    return p


@pytest.mark.parametrize("min_agents,windows,scored", [(0, 4, 4), (1, 3, 4), (2, 1, 2)])
def test_tiny_counts(tiny: Path, min_agents: int, windows: int, scored: int):
    got = list(iter_eth_ucy_scenarios(tiny, obs_len=2, pred_len=1, min_agents=min_agents))
    assert len(got) == windows
    assert sum(int(s.scored_mask.sum()) for s in got) == scored
    assert count_eth_ucy_windows(tiny, obs_len=2, pred_len=1, min_agents=min_agents) == (windows, scored)


def test_tiny_min_agents_too_high(tiny: Path):
    with pytest.raises(EmptyInputError, match="tiny.txt"):
        list(iter_eth_ucy_scenarios(tiny, obs_len=2, pred_len=1, min_agents=3))


def test_tiny_skip(tiny: Path):
    got = list(iter_eth_ucy_scenarios(tiny, obs_len=2, pred_len=1, skip=2))
    assert [s.scenario_id for s in got] == ["tiny-000000", "tiny-000020"]
    assert sum(int(s.scored_mask.sum()) for s in got) == 3


def test_tiny_window_contents(tiny: Path):
    w = {s.scenario_id: s for s in iter_eth_ucy_scenarios(tiny, obs_len=2, pred_len=1, min_agents=0)}
    assert list(w) == ["tiny-000000", "tiny-000010", "tiny-000020", "tiny-000030"]
    w0 = w["tiny-000000"]
    assert w0.track_ids.tolist() == ["1", "2", "3", "5"]
    assert w0.category.tolist() == [TrackCategory.SCORED, TrackCategory.UNSCORED, TrackCategory.UNSCORED,
                                    TrackCategory.SCORED]
    assert w0.valid.tolist() == [[True, True, True], [False, True, True], [False, False, True],
                                 [True, True, True]]
    assert w0.positions[3].tolist() == [[5, 5], [5, 6], [5, 7]]
    assert w0.positions[1].tolist() == [[0, 0], [2, 2], [2.5, 2.5]]  # invalid step filled with 0
    assert w0.num_observed == 2 and w0.num_steps == 3
    w2 = w["tiny-000020"]
    assert w2.track_ids.tolist() == ["1", "2", "3", "4", "5"]
    assert w2.scored_mask.tolist() == [False, False, True, False, False]
    assert w2.positions[2].tolist() == [[3, 3], [3.5, 3.5], [4, 4]]
    assert w2.valid[3].tolist() == [False, False, True]
    assert w["tiny-000030"].scored_mask.sum() == 0
    assert all(s.source == "eth-ucy/tiny" for s in w.values())


def test_folder_of_files(tiny: Path, tmp_path: Path):
    (tmp_path / "b_copy.txt").write_text(TINY)
    (tmp_path / "notes.md").write_text("ignored")
    got = [s.scenario_id for s in iter_eth_ucy_scenarios(tmp_path, obs_len=2, pred_len=1)]
    assert got == ["b_copy-000000", "b_copy-000010", "b_copy-000020",
                   "tiny-000000", "tiny-000010", "tiny-000020"]


# -- bad input ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text,err,needle",
    [
        ("0\t1\t1.0\t2.0\n10\t1\t1.0\n", SchemaError, "line 2"),
        ("0\t1\t1.0\t2.0\n\n10\t1\t1.0\t2.0\t9\n", SchemaError, "line 3"),
        ("0,1,1.0,2.0\n", SchemaError, "line 1"),
        ("0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n", SchemaError, "line 2"),
        ("0\t1\t1.0\t2.0\n10\t1\tnan\t2.0\n", ValueRangeError, "line 2"),
        ("0\t1\t1.0\t2.0\n10\t1\t1.0\tinf\n", ValueRangeError, "line 2"),
        ("0\t1\t1.0\t2.0\n0\t1\t1.5\t2.0\n10\t1\t1.0\t2.0\n", ValueRangeError, "duplicated"),
    ],
)
def test_bad_file(tmp_path: Path, text: str, err, needle: str):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(err, match="bad.txt") as ei:
        list(iter_eth_ucy_scenarios(p, obs_len=1, pred_len=1))
    assert needle in str(ei.value)


def test_bad_file_line_number_in_big_file(eth_ucy_dir: Path, tmp_path: Path):
    lines = (eth_ucy_dir / "zara1" / "test" / "crowds_zara01.txt").read_text().splitlines()
    lines[4000] = lines[4000] + "\t7"
    p = tmp_path / "zara_bad.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(SchemaError, match=r"zara_bad.txt.*line 4001"):
        read_eth_ucy_file(p)


def test_empty_inputs(tmp_path: Path):
    with pytest.raises(NotFoundError, match="missing"):
        iter_eth_ucy_scenarios(tmp_path / "missing")
    with pytest.raises(EmptyInputError, match=str(tmp_path)):
        iter_eth_ucy_scenarios(tmp_path)  # no .txt files: raised at call time
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(EmptyInputError, match=str(tmp_path)):
        list(iter_eth_ucy_scenarios(tmp_path))
    short = tmp_path / "short.txt"  # 19 unique frames < seq_len 20
    short.write_text("".join(f"{10 * k}\t1\t{k}.0\t0.0\n" for k in range(19)))
    with pytest.raises(EmptyInputError, match="short.txt"):
        list(iter_eth_ucy_scenarios(short))
