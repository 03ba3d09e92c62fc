"""Operator authentication for the console, pure and stdlib only.

- Passwords are stored as scrypt hashes (``scrypt$n$r$p$salt$hash``, salt and hash in
  base64), made by ``bris console hash-password``; the plain password is never stored.
- A login gives a session token ``operator.expiry.signature`` (HMAC-SHA256 over the
  operator and expiry with the server's secret), sent as an HttpOnly, SameSite=Strict
  cookie. Nothing is kept on the server, so a restart with a new random secret logs
  everyone out (the safe direction).
- Failed logins are limited per client address (:class:`LoginLimiter`).

Comparisons of secrets use :func:`hmac.compare_digest` (constant time).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
from collections import deque
from dataclasses import dataclass, field

SCHEME = "scrypt"
#: scrypt cost: n = 2**14, r = 8, p = 1 takes ~50 ms and 16 MiB, OWASP's floor for scrypt.
DEFAULT_N = 2**14
DEFAULT_R = 8
DEFAULT_P = 1
SALT_BYTES = 16
HASH_BYTES = 32
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class AuthError(ValueError):
    """A malformed stored hash or token; the message says what is wrong."""


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).decode("ascii").rstrip("=")


def _unb64(text: str) -> bytes:
    try:
        return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
    except (ValueError, TypeError) as exc:
        raise AuthError(f"not base64: {exc}") from None


def hash_password(
    password: str, *, n: int = DEFAULT_N, r: int = DEFAULT_R, p: int = DEFAULT_P
) -> str:
    if not password:
        raise AuthError("an empty password cannot be used")
    salt = secrets.token_bytes(SALT_BYTES)
    digest = _scrypt(password, salt, n, r, p)
    return f"{SCHEME}${n}${r}${p}${_b64(salt)}${_b64(digest)}"


def _scrypt(password: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return hashlib.scrypt(
        password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=HASH_BYTES, maxmem=2**26
    )


def check_hash_format(stored: str) -> str:
    """``stored`` if it is a hash this module made, else :class:`AuthError` saying why."""
    parts = stored.split("$")
    if len(parts) != 6 or parts[0] != SCHEME:
        raise AuthError(
            "expected scrypt$N$R$P$SALT$HASH (make one with `bris console hash-password`)"
        )
    try:
        n, r, p = (int(x) for x in parts[1:4])
    except ValueError:
        raise AuthError("scrypt parameters N, R, P must be integers") from None
    if n < 2 or n & (n - 1) or r < 1 or p < 1:
        raise AuthError("scrypt N must be a power of two >= 2, R and P >= 1")
    _unb64(parts[4])
    if len(_unb64(parts[5])) != HASH_BYTES:
        raise AuthError(f"the hash must be {HASH_BYTES} bytes")
    return stored


def verify_password(password: str, stored: str) -> bool:
    check_hash_format(stored)
    _, n, r, p, salt, digest = stored.split("$")
    candidate = _scrypt(password, _unb64(salt), int(n), int(r), int(p))
    return hmac.compare_digest(candidate, _unb64(digest))


#: A well-formed hash no password matches: checked for unknown names, so the time a failed
#: login takes does not tell a known operator name from an unknown one.
_PARAMETERS = (SCHEME, str(DEFAULT_N), str(DEFAULT_R), str(DEFAULT_P))
DUMMY_HASH = "$".join((*_PARAMETERS, _b64(bytes(SALT_BYTES)), _b64(bytes(HASH_BYTES))))


# --- session tokens -----------------------------------------------------------------------


def _signature(secret: bytes, payload: str) -> str:
    return _b64(hmac.new(secret, payload.encode("utf-8"), hashlib.sha256).digest())


def issue_token(secret: bytes, operator: str, now_s: float, ttl_s: float) -> str:
    if not NAME_PATTERN.match(operator):
        raise AuthError(f"operator name {operator!r}: letters, digits, _ . - only")
    payload = f"{operator}.{int(now_s + ttl_s)}"
    return f"{payload}.{_signature(secret, payload)}"


def operator_of(secret: bytes, token: str | None, now_s: float) -> str | None:
    """The operator a valid, unexpired token names; None for anything else."""
    if not token:
        return None
    payload, _, signature = token.rpartition(".")
    operator, _, expiry = payload.rpartition(".")
    if not operator or not expiry or not signature:
        return None
    if not hmac.compare_digest(_signature(secret, payload).encode(), signature.encode()):
        return None
    try:
        if int(expiry) < now_s:
            return None
    except ValueError:
        return None
    return operator if NAME_PATTERN.match(operator) else None


# --- failed-login limiting ----------------------------------------------------------------


@dataclass
class LoginLimiter:
    """At most ``max_failures`` failed logins per client within ``window_s``."""

    max_failures: int = 5
    window_s: float = 60.0
    _failures: dict[str, deque[float]] = field(default_factory=dict)

    def allowed(self, client: str, now_s: float) -> bool:
        recent = self._failures.get(client)
        if recent is None:
            return True
        while recent and now_s - recent[0] > self.window_s:
            recent.popleft()
        if not recent:
            del self._failures[client]
            return True
        return len(recent) < self.max_failures

    def failed(self, client: str, now_s: float) -> None:
        self._failures.setdefault(client, deque()).append(now_s)

    def succeeded(self, client: str) -> None:
        self._failures.pop(client, None)
