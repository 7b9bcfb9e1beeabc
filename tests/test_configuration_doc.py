"""The settings object is the one reader of ``CURATOR_*`` and docs/configuration.md is its table."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from curator.settings import Settings, markdown_table, setting_fields, with_table
from storage.errors import InputError

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "configuration.md"
PACKAGES = ("storage", "model", "curator", "jobs", "api")
SETTINGS_MODULE = REPO / "storage" / "settings.py"
VARIABLE = re.compile(r"CURATOR_[A-Z0-9_]+")


def test_the_doc_table_is_generated_from_the_settings():
    doc = DOC.read_text()
    assert with_table(doc) == doc, "docs/configuration.md is stale: run `python -m curator.settings " \
                                   "docs/configuration.md`"
    for f in setting_fields():
        assert f"`{f.metadata['env']}`" in markdown_table()


def test_every_setting_has_a_curator_variable_and_a_meaning():
    names = [f.metadata["env"] for f in setting_fields()]
    assert len(set(names)) == len(names)
    assert all(VARIABLE.fullmatch(n) for n in names)
    assert all(f.metadata["meaning"] for f in setting_fields())


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def test_no_module_but_the_settings_names_a_curator_variable():
    """A bare ``"CURATOR_X"`` string in code (not prose) is how a variable gets read: os.environ,
    getenv, Typer's envvar=. Only storage/settings.py may hold one."""
    offenders = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if path == SETTINGS_MODULE:
                continue
            tree = ast.parse(path.read_text(), str(path))
            docs = _docstrings(tree)
            for node in ast.walk(tree):
                if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                        and VARIABLE.fullmatch(node.value)):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}: {node.value}")
    assert not offenders, "read it through curator.settings.Settings instead:\n" + "\n".join(offenders)


def test_from_env_parses_and_treats_empty_as_unset():
    s = Settings.from_env({"CURATOR_CATALOGUE": "", "CURATOR_JOB_LEASE_S": "1.5",
                           "CURATOR_MAX_BODY_BYTES": "10", "CURATOR_DATA_ROOTS": "s3://lake/av2:/mnt/data",
                           "CURATOR_SCORES": "/srv/scores"})
    assert s.catalogue_url == "sqlite:///./curator.db" and "catalogue_url" not in s.explicit
    assert s.job_lease_s == 1.5 and s.max_body_bytes == 10
    assert s.data_roots == ("s3://lake/av2", "/mnt/data")
    assert s.scores_root == Path("/srv/scores") and s.given("scores_root") == Path("/srv/scores")
    assert s.given("catalogue_url") is None
    assert s.archive_path == Path("runs") / "archive"
    assert Settings.from_env({"CURATOR_ARCHIVE": "/a"}).archive_path == Path("/a")


def test_flags_override_and_are_remembered_as_given():
    env = Settings.from_env({"CURATOR_CATALOGUE": "sqlite:///env.db"})
    s = env.replace(catalogue_url="sqlite:///flag.db", server_url=None)
    assert s.catalogue_url == "sqlite:///flag.db" and s.server_url is None
    assert s.explicit == {"catalogue_url"}


def test_a_bad_value_names_its_variable():
    with pytest.raises(InputError, match="CURATOR_JOB_LEASE_S"):
        Settings.from_env({"CURATOR_JOB_LEASE_S": "soon"})
