"""Tags and saved views in the catalogue, on SQLite and PostgreSQL (the ``catalogue`` fixture)."""

from __future__ import annotations

import pytest

from storage.catalogue.tags import add_to_tag, create_tag, find_tag, get_tag, list_tags, remove_from_tag, tag_scenarios
from storage.catalogue.views import create_view, delete_view, get_view, list_views
from storage.errors import ConflictError, NotFoundError, ValueRangeError


@pytest.fixture
def cat(catalogue):
    return catalogue


def test_tags_add_remove_and_list(cat):
    t = create_tag(cat, "hard-turns", "by hand")
    assert (t.name, t.count) == ("hard-turns", 0)
    assert add_to_tag(cat, t.id, ["b", "a", "b"]) == {"added": 2, "count": 2}
    assert add_to_tag(cat, t.id, ["a", "c"]) == {"added": 1, "count": 3}  # 'a' already there
    assert tag_scenarios(cat, t.id) == ["a", "b", "c"]
    assert remove_from_tag(cat, t.id, ["a", "zz"]) == {"removed": 1, "count": 2}
    assert tag_scenarios(cat, t.id) == ["b", "c"]
    assert find_tag(cat, "hard-turns").id == t.id and get_tag(cat, t.id).count == 2
    t2 = create_tag(cat, "other")
    assert [x.name for x in list_tags(cat)] == ["hard-turns", "other"]
    assert [x.id for x in list_tags(cat, after_id=t.id)] == [t2.id]
    with pytest.raises(ConflictError):
        create_tag(cat, "other")
    with pytest.raises(NotFoundError) as e:
        find_tag(cat, "nope")
    assert e.value.field == "tag"
    with pytest.raises(NotFoundError):
        add_to_tag(cat, 999, ["x"])
    for bad in ("", "-x", "a b", "x" * 65):
        with pytest.raises(ValueRangeError):
            create_tag(cat, bad)
    with pytest.raises(ValueRangeError):
        add_to_tag(cat, t.id, [""])


def test_views_store_canonical_filters(cat):
    v = create_view(cat, "rare-peds", {"agent_type": ["pedestrian"], "ranges": {"u_agent": [2, None]},
                                       "behaviour": ["u_turn", "turn"]}, tag="hard-turns")
    assert v.filters == {"scored_only": True, "agent_type": [1], "ranges": {"u_agent": {"min": 2.0}},
                         "behaviour": ["turn", "u_turn"]}
    assert get_view(cat, v.id) == v and v.score_filters().agent_type == (1,)
    assert [x.id for x in list_views(cat)] == [v.id]
    with pytest.raises(ConflictError):
        create_view(cat, "rare-peds")
    with pytest.raises(ValueRangeError) as e:
        create_view(cat, "bad", {"ranges": {"nope": [1, 2]}})
    assert e.value.field == "ranges"
    delete_view(cat, v.id)
    with pytest.raises(NotFoundError):
        get_view(cat, v.id)
