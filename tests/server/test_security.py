"""Password hashing (Argon2id) and tokens (random, stored as SHA-256): what is stored never
reveals the secret, checks are exact, and weak passwords are refused with the rule."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.errors import InvalidInput
from server import security

passwords = st.text(min_size=security.MIN_PASSWORD_LENGTH, max_size=40).filter(str.strip)


@settings(max_examples=8, deadline=None)
@given(password=passwords, other=passwords)
def test_a_password_verifies_only_against_its_own_hash(password, other):
    stored = security.hash_password(password)
    assert password not in stored and stored.startswith("$argon2id$")
    assert security.verify_password(stored, password)
    assert security.verify_password(stored, other) == (other == password)
    assert not security.needs_rehash(stored)


@pytest.mark.parametrize("password", ["", "short", " " * 20, "elevenchars"])
def test_weak_passwords_are_refused_with_the_rule(password):
    with pytest.raises(InvalidInput, match=r"at least 12 characters|only whitespace"):
        security.hash_password(password)


def test_a_malformed_stored_hash_never_verifies():
    assert not security.verify_password("not-a-hash", "correct horse battery")


def test_tokens_are_random_and_only_their_digest_is_kept():
    tokens = [security.new_token() for _ in range(50)]
    assert len({t.secret for t in tokens}) == 50
    for token in tokens:
        assert token.secret.startswith("cp_") and len(token.secret) > 40
        assert token.digest == security.token_digest(token.secret)
        assert token.secret not in token.digest and len(token.digest) == 64
        assert token.prefix == token.secret[:8]
        assert security.same_digest(token.digest, security.token_digest(token.secret))
    assert not security.same_digest(tokens[0].digest, tokens[1].digest)
