"""Suite-wide pytest hooks (keep this file small; areas add fixtures in their own modules)."""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run `docker`-marked tests (the compose smoke) after everything else (issue 8)."""
    items.sort(key=lambda it: it.get_closest_marker("docker") is not None)
