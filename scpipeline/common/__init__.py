"""Shared machinery above the core: parameter files (TOML) and worker processes."""
