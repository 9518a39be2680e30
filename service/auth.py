"""Bearer tokens: random secrets shown once, stored only as their sha256, with a role.

Policy: every API route needs a token (user or admin); `/admin/*` needs an admin token.
Only `/livez`, `/readyz`, `/metrics` and the OpenAPI pages are open, so a deployment
never serves checkpoints or uploaded target data to someone without a token.
"""

from __future__ import annotations

import hashlib
import secrets

from service.errors import AuthError
from service.stores.metadata import MetadataStore
from service.stores.records import Role, TokenRecord

TOKEN_PREFIX = "immp_"


def hash_secret(secret: str) -> str:
    # A 256-bit random secret needs no salt or slow hash: nothing to brute-force.
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(store: MetadataStore, name: str, role: Role) -> tuple[str, TokenRecord]:
    """A new token; the secret is returned here once and never stored."""
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    return secret, store.add_token(name, role, hash_secret(secret))


def ensure_token(store: MetadataStore, name: str, role: Role, secret: str) -> TokenRecord:
    """Register a secret given from outside (bootstrap admin token) unless already known."""
    existing = store.find_token(hash_secret(secret))
    return existing if existing is not None else store.add_token(name, role, hash_secret(secret))


def authenticate(store: MetadataStore, secret: str | None) -> TokenRecord:
    """The live token for a bearer secret, or AuthError (401)."""
    if not secret:
        raise AuthError(
            "this endpoint needs `Authorization: Bearer TOKEN` (make one with `immp token create`)",
            code="missing_token",
        )
    token = store.find_token(hash_secret(secret))
    if token is None or token.revoked:
        raise AuthError("the bearer token is unknown or revoked", code="invalid_token")
    return token


def require_role(token: TokenRecord, role: Role) -> TokenRecord:
    if role is Role.ADMIN and token.role is not Role.ADMIN:
        raise AuthError(f"token '{token.name}' is not an admin token", code="forbidden")
    return token
