"""Readers and writers of the scene contract (docs/scene-format.md)."""
