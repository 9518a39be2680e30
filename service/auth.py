"""Bearer tokens: random secrets shown once, stored only as their sha256, with a role.

Policy: every API route needs a token; `/admin/*` needs an admin token and registering a
checkpoint a contributor (or admin) token. Only `/livez`, `/readyz`, `/metrics` and the
OpenAPI pages are open, so a deployment never serves checkpoints or uploaded target data
to someone without a token. A token may expire; an expired or revoked one is unknown.
"""

from __future__ import annotations

import hashlib
import secrets
from datetime import UTC, datetime, timedelta

from service.errors import AuthError
from service.fresh_cache import FreshCache
from service.stores.metadata import MetadataStore
from service.stores.records import Role, TokenRecord

TOKEN_PREFIX = "immp_"
# A token revoked through this process is refused at once (fresh_cache.py), one revoked
# by another process within this long.
TOKEN_TTL_SECONDS = 1.0
MAX_CACHED_TOKENS = 1024

KnownTokens = FreshCache[str, TokenRecord]  # secret sha256 -> its row, found tokens only


def known_tokens(store: MetadataStore) -> KnownTokens:
    return FreshCache(store, TOKEN_TTL_SECONDS, MAX_CACHED_TOKENS)


def hash_secret(secret: str) -> str:
    # A 256-bit random secret needs no salt or slow hash: nothing to brute-force.
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(
    store: MetadataStore, name: str, role: Role, *, lifetime: timedelta | None = None
) -> tuple[str, TokenRecord]:
    """A new token (expiring after `lifetime`, if given); the secret is returned once."""
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    expires_at = None if lifetime is None else datetime.now(UTC) + lifetime
    return secret, store.add_token(name, role, hash_secret(secret), expires_at)


def ensure_token(store: MetadataStore, name: str, role: Role, secret: str) -> TokenRecord:
    """Register a secret given from outside (bootstrap admin token) unless already known."""
    existing = store.find_token(hash_secret(secret))
    return existing if existing is not None else store.add_token(name, role, hash_secret(secret))


def authenticate(
    store: MetadataStore, secret: str | None, known: KnownTokens | None = None
) -> TokenRecord:
    """The live token for a bearer secret, or AuthError (401); looked up in `known` first."""
    if not secret:
        raise AuthError(
            "this endpoint needs `Authorization: Bearer TOKEN` (make one with `immp token create`)",
            code="missing_token",
        )
    digest = hash_secret(secret)
    token = (
        store.find_token(digest)
        if known is None
        else known.load(digest, lambda: store.find_token(digest))
    )
    if token is None or token.revoked or is_expired(token):
        raise AuthError("the bearer token is unknown, revoked or expired", code="invalid_token")
    return token


def is_expired(token: TokenRecord) -> bool:
    return token.expires_at is not None and token.expires_at <= datetime.now(UTC)


# Each role may do what the roles before it may.
ROLE_RANK = {Role.USER: 0, Role.CONTRIBUTOR: 1, Role.ADMIN: 2}


def require_role(token: TokenRecord, role: Role) -> TokenRecord:
    if ROLE_RANK[token.role] < ROLE_RANK[role]:
        raise AuthError(
            f"token '{token.name}' is not a{'n' if role is Role.ADMIN else ''} {role} token",
            code="forbidden",
        )
    return token


def may_access(token: TokenRecord, owner_id: str | None) -> bool:
    """Whether `token` may read or change a row owned by `owner_id` (None: no user owns it)."""
    return token.role is Role.ADMIN or (owner_id is not None and owner_id == token.id)


def is_known(known: KnownTokens, secret: str | None) -> bool:
    """Whether `authenticate` can answer for `secret` from memory (no query to wait for)."""
    return secret is not None and known.get(hash_secret(secret)) is not None
