"""Operator authentication: scrypt hashes, signed session tokens, failed-login limiting."""

from __future__ import annotations

import pytest

from bris.services.console.auth import (
    DUMMY_HASH,
    AuthError,
    LoginLimiter,
    check_hash_format,
    hash_password,
    issue_token,
    operator_of,
    verify_password,
)

# Cheap scrypt parameters keep the tests fast; the format and the check are the same.
FAST = {"n": 2**4, "r": 1, "p": 1}
SECRET = b"k" * 32


def test_hash_and_verify() -> None:
    stored = hash_password("correct horse", **FAST)
    assert stored.startswith("scrypt$16$1$1$")
    assert "correct horse" not in stored
    assert verify_password("correct horse", stored)
    assert not verify_password("correct horsE", stored)
    assert hash_password("correct horse", **FAST) != stored  # salted


def test_default_cost_verifies() -> None:
    stored = hash_password("pw")
    assert stored.startswith("scrypt$16384$8$1$") and verify_password("pw", stored)


def test_empty_password_refused() -> None:
    with pytest.raises(AuthError, match="empty"):
        hash_password("")


@pytest.mark.parametrize(
    ("stored", "why"),
    [
        ("plaintext", "expected scrypt"),
        ("bcrypt$1$1$1$AA$AA", "expected scrypt"),
        ("scrypt$x$8$1$AA$AA", "integers"),
        ("scrypt$1000$8$1$AA$AA", "power of two"),
        ("scrypt$16$1$1$AAAA$AAAA", "32 bytes"),
    ],
)
def test_bad_stored_hashes_say_why(stored: str, why: str) -> None:
    with pytest.raises(AuthError, match=why):
        check_hash_format(stored)


def test_dummy_hash_is_well_formed_and_matches_nothing() -> None:
    assert check_hash_format(DUMMY_HASH) == DUMMY_HASH
    assert not verify_password("", DUMMY_HASH)
    assert not verify_password("password", DUMMY_HASH)


def test_tokens() -> None:
    token = issue_token(SECRET, "alice", now_s=1000.0, ttl_s=60.0)
    assert operator_of(SECRET, token, now_s=1030.0) == "alice"
    assert operator_of(SECRET, token, now_s=1061.0) is None  # expired
    assert operator_of(b"other" * 8, token, now_s=1030.0) is None  # another server's secret
    forged = token.replace("alice", "mallory")
    assert operator_of(SECRET, forged, now_s=1030.0) is None
    payload, _, signature = token.rpartition(".")
    longer = f"alice.{int(payload.split('.')[1]) + 9999}.{signature}"
    assert operator_of(SECRET, longer, now_s=1030.0) is None  # expiry is signed
    for junk in (None, "", "abc", "..", "a.b.c", "alice.1060.é"):
        assert operator_of(SECRET, junk, now_s=1030.0) is None


def test_dotted_operator_names_round_trip() -> None:
    token = issue_token(SECRET, "dr.smith", now_s=0.0, ttl_s=10.0)
    assert operator_of(SECRET, token, now_s=1.0) == "dr.smith"


def test_bad_operator_names_refused() -> None:
    with pytest.raises(AuthError, match="operator name"):
        issue_token(SECRET, "bad name", now_s=0.0, ttl_s=10.0)


def test_login_limiter() -> None:
    limiter = LoginLimiter(max_failures=3, window_s=60.0)
    for t in (0.0, 1.0, 2.0):
        assert limiter.allowed("10.0.0.1", t)
        limiter.failed("10.0.0.1", t)
    assert not limiter.allowed("10.0.0.1", 3.0)
    assert limiter.allowed("10.0.0.2", 3.0)  # per client
    assert limiter.allowed("10.0.0.1", 61.5)  # the oldest failure left the window
    limiter.failed("10.0.0.1", 61.5)
    limiter.succeeded("10.0.0.1")
    assert limiter.allowed("10.0.0.1", 62.0)
