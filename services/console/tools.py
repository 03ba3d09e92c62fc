"""``bris console hash-password``: make the stored form of an operator password."""

from __future__ import annotations

import getpass
import json
import sys

from bris.services.console.auth import AuthError, hash_password


def read_password() -> str:
    if sys.stdin.isatty():
        first = getpass.getpass("operator password: ")
        if getpass.getpass("again: ") != first:
            raise AuthError("the two passwords differ")
        return first
    return sys.stdin.readline().rstrip("\r\n")


def hash_password_command(as_json: bool) -> int:
    try:
        stored = hash_password(read_password())
    except AuthError as exc:
        print(f"bris console hash-password: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"hash": stored}) if as_json else stored)
    return 0
