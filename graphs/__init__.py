"""Declarative graph recipes (TOML), shipped as package data; see README.md here."""
