"""One registry shape serves adapters, node kinds and skills: built-ins, an entry-point group, "module:attr"."""

from __future__ import annotations

import pytest

from protege.agents.demonstrators import skills
from protege.console import nodekinds
from protege.hardware import adapter
from protege.runtime.registry import LoadError, Registry, UnknownName
from support.dists import fake_distribution

MODULE = """
    class Good:
        def decide(self, view, me, profile, rng):
            return "forward"

    class Bad:
        pass
"""


def test_builtins_win_over_entry_points_and_unknown_names_list_the_known(tmp_path, monkeypatch):
    fake_distribution(tmp_path, """
        [protege.test_things]
        extra = fake_things:Good
        core = fake_things:Bad
    """, MODULE, "fake_things")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry("thing", "protege.test_things", {"core": "fake_things:Good"})
    assert reg.targets() == {"core": "fake_things:Good", "extra": "fake_things:Good"}  # the built-in won
    assert reg.load("extra").__name__ == "Good"
    with pytest.raises(UnknownName, match=r"unknown thing 'nope'; known: core, extra \(more register under the "
                                          r"'protege.test_things' entry-point group\)"):
        reg.load("nope")
    with pytest.raises(UnknownName):
        reg.load("fake_things:Good")  # a path is a name only where the registry allows it


def test_paths_checks_and_import_errors(tmp_path, monkeypatch):
    fake_distribution(tmp_path, "", MODULE, "fake_things2")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry("thing", "protege.test_none", {}, check=lambda o: "" if hasattr(o, "decide") else "no decide",
                   allow_paths=True)
    assert reg.load("fake_things2:Good").__name__ == "Good"
    with pytest.raises(LoadError, match="'fake_things2:Bad': no decide"):
        reg.load("fake_things2:Bad")
    with pytest.raises(LoadError, match="fake_things2 has no 'Nothing'"):
        reg.load("fake_things2:Nothing")
    with pytest.raises(LoadError, match="its module cannot be imported"):
        reg.load("not_a_module_anywhere:X")


def test_the_three_registries_are_one_shape():
    for reg in (adapter.REGISTRY, nodekinds.REGISTRY, skills.REGISTRY):
        assert isinstance(reg, Registry) and reg.group.startswith("protege.")
        for name in reg.names():
            assert ":" in reg.target(name)
    assert skills.REGISTRY.allow_paths and not adapter.REGISTRY.allow_paths


def test_a_third_party_skill_registers_under_protege_skills(tmp_path, monkeypatch):
    fake_distribution(tmp_path, """
        [protege.skills]
        striker = fake_striker:Good
    """, MODULE, "fake_striker")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "striker" in skills.known_skills()
    assert skills.make_skill("striker").decide(None, "me", None, None) == "forward"
