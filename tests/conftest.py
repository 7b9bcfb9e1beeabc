"""Shared fixtures. Tests that need ../shared/data skip without it, or fail under CI's
CURATOR_REQUIRE_SHARED_DATA=1. Under pytest-xdist (``make test``: ``--dist loadgroup``) each test
file runs in one process, and the API and dashboard files together in one, in their serial order:
they share session servers, and some assert on what earlier files left there."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CURATOR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CURATOR_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(f"shared data required (CURATOR_REQUIRE_SHARED_DATA=1) but {path} is missing")
        pytest.skip(f"shared data not available at {path}")
    return path


SERVER_DIRS = ("api", "ui")  # the test directories whose files share one server per process


def pytest_collection_modifyitems(config, items) -> None:
    """xdist groups: the API and dashboard tests as one unit, every other test file as one."""
    for item in items:
        # schemathesis (4.32 on pytest 9.2) names each operation's test "fn[GET /path]" but gives them
        # all the node id "file::fn"; xdist schedules by node id, so all but one would silently not run
        base, bracket, label = item.name.partition("[")
        if bracket and not item.nodeid.endswith("]"):
            item._id = item.parent.id.child(base).with_params(label.removesuffix("]"))
        rel = Path(item.path).resolve().relative_to(REPO_ROOT / "tests")
        group = "servers" if rel.parts[0] in SERVER_DIRS else rel.as_posix()
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def eth_ucy_dir(shared_data: Path) -> Path:
    return _require(shared_data / "eth_ucy")


@pytest.fixture(scope="session")
def av2_val_dir(shared_data: Path) -> Path:
    return _require(shared_data / "argoverse2" / "motion_forecasting" / "val")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tests run on a shared 2-core box next to other processes: oversubscribed intra-op threads
    make small CPU kernels 10-50x slower, so tests use one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
