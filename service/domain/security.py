"""Bearer tokens: gateway tokens are random, shown once, and stored as their sha256."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence

GATEWAY_TOKEN_PREFIX = "mgw_"


def new_gateway_token() -> str:
    """Return a fresh high-entropy gateway token (256 random bits)."""
    return GATEWAY_TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """Return the sha256 hex digest under which a token is stored.

    A plain hash (no salt, no slow KDF) is enough for 256-bit random tokens: there is
    nothing to brute-force, and it allows an indexed lookup by hash.
    """
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def tokens_equal(given: str, expected: str) -> bool:
    """Compare two secrets in constant time."""
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def is_admin_token(given: str, admin_tokens: Sequence[str]) -> bool:
    """Whether ``given`` is one of the accepted admin tokens (each compared in constant time, all of them)."""
    matches = [tokens_equal(given, token) for token in admin_tokens]
    return any(matches)
