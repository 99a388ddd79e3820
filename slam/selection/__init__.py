"""slam/selection package."""
