"""Suite-wide pytest hooks (keep this file small; areas add fixtures in their own modules)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from netem.nsutil import Topology, cleanup_stale


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run `docker`-marked tests (the compose smoke) after everything else (issue 8)."""
    items.sort(key=lambda it: it.get_closest_marker("docker") is not None)


@pytest.fixture
def topo() -> Iterator[Topology]:
    """A fresh sender/router/receiver namespace topology (netns tests), always deleted."""
    cleanup_stale()
    t = Topology.new().create()
    try:
        yield t
    finally:
        t.destroy()
        cleanup_stale()
