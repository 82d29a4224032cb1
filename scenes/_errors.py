"""The scene layer's error (its own module, so every scenes module can raise it without
importing the config module)."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A scene parameter breaks its rule."""
