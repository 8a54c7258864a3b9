"""Passwords and API tokens: what is stored, how it is checked, what is never kept.

* Passwords are hashed with Argon2id (argon2-cffi's defaults: RFC 9106's second recommended
  parameter set); only the hash is stored, and a hash made with older parameters is flagged
  for re-hashing at the next successful login.
* API and login tokens are 32 random bytes (``secrets.token_urlsafe``) with a ``cp_`` prefix;
  the database keeps their SHA-256 (a token has 256 bits of entropy, so a fast hash is safe
  and lets the server find the token by its hash) and the first 8 characters for display.
  The token itself is shown once, when it is made.
* Comparison of secrets is constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from control.errors import InvalidInput

_HASHER = PasswordHasher()
TOKEN_PREFIX = "cp_"
MIN_PASSWORD_LENGTH = 12
"""Operators' passwords guard a robot next to a person's head: at least 12 characters."""


def check_password_policy(password: str) -> str:
    """The password if it is acceptable.

    Raises:
        InvalidInput: shorter than :data:`MIN_PASSWORD_LENGTH`, or only whitespace.
    """
    if not isinstance(password, str) or len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidInput(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    if not password.strip():
        raise InvalidInput("the password must not be only whitespace")
    return password


def hash_password(password: str) -> str:
    """An Argon2id hash of ``password`` (checked against the policy first).

    Raises:
        InvalidInput: the password breaks the policy.
    """
    return _HASHER.hash(check_password_policy(password))


def verify_password(password_hash: str, password: str) -> bool:
    """Whether ``password`` matches the stored hash (False for a malformed hash too)."""
    try:
        return _HASHER.verify(password_hash, password)
    except (VerifyMismatchError, VerificationError, InvalidHashError):
        return False


def needs_rehash(password_hash: str) -> bool:
    """The hash was made with other parameters than today's: re-hash at the next login."""
    return _HASHER.check_needs_rehash(password_hash)


@dataclass(frozen=True)
class NewToken:
    """A token as made: ``secret`` is shown once; ``digest`` and ``prefix`` are stored."""

    secret: str
    digest: str
    prefix: str


def new_token() -> NewToken:
    """A fresh random token (module docstring)."""
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    return NewToken(secret, token_digest(secret), secret[:8])


def token_digest(secret: str) -> str:
    """SHA-256 hex digest of a token, the form the database keeps."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def same_digest(a: str, b: str) -> bool:
    """Constant-time comparison of two digests."""
    return hmac.compare_digest(a.encode("ascii"), b.encode("ascii"))
