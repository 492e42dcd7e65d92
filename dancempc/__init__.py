"""dancempc: trajectory correction for a wheeled dance-partner robot."""

__version__ = "0.2.0"
"""The package version (the single source: pyproject.toml reads it)."""
