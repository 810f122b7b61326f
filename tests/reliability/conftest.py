"""Fixtures of the reliability tests (the registry tests' RC-fake readings are reused)."""

from __future__ import annotations

from tests.registry.conftest import rc_records  # noqa: F401  (fixture)
