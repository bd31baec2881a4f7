"""The suite runs on two pytest-xdist workers (pyproject: ``-n 2 --dist loadgroup``).

Tests that use a module-scoped fixture of this suite (a flight, a trained model, a SITL process)
are put in one xdist group per module, so that one worker does that work once; with plain load
scheduling each worker would build the fixture again. Every other test goes to whichever worker
is free. Without xdist (``-p no:xdist``, ``-n 0``) nothing changes.
"""
from __future__ import annotations

import pytest

SHARED_SCOPES = ("module", "package", "session")


def _shares_a_fixture(item: pytest.Item) -> bool:
    """A fixture of the suite itself (not a plugin's, such as tmp_path_factory) kept across tests."""
    defs = getattr(item, "_fixtureinfo", None)
    if defs is None:
        return False
    for name in item.fixturenames:
        fixturedefs = defs.name2fixturedefs.get(name) or ()
        if any(fd.scope in SHARED_SCOPES and fd.baseid for fd in fixturedefs):
            return True
    return False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        if _shares_a_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
