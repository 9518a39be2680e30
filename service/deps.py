"""What a route can ask for, as `Annotated` aliases (tests swap them via dependency_overrides)."""

from __future__ import annotations

from typing import Annotated

from anyio import to_thread
from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import KnownTokens, authenticate, is_known, require_role
from service.auth_gate import TOKEN_STATE_KEY
from service.settings import Settings
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore
from service.stores.records import Role, TokenRecord

# auto_error=False: a missing token is our own 401 problem, not FastAPI's 403 body.
_bearer = HTTPBearer(auto_error=False, description="`immp token create [--admin]`")


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_metadata_store(request: Request) -> MetadataStore:
    store: MetadataStore = request.app.state.metadata_store
    return store


def get_blob_store(request: Request) -> BlobStore:
    store: BlobStore = request.app.state.blob_store
    return store


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetadataStoreDep = Annotated[MetadataStore, Depends(get_metadata_store)]
BlobStoreDep = Annotated[BlobStore, Depends(get_blob_store)]
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


async def get_user_token(request: Request, credentials: Credentials) -> TokenRecord:
    # Async, so that a known token costs no thread hop; a lookup runs in a worker thread.
    # Requests with a body were authenticated from their headers already (auth_gate.py).
    checked = getattr(request.state, TOKEN_STATE_KEY, None)
    if isinstance(checked, TokenRecord):
        return checked
    store: MetadataStore = request.app.state.metadata_store
    known: KnownTokens = request.app.state.known_tokens
    secret = None if credentials is None else credentials.credentials
    if is_known(known, secret):
        return authenticate(store, secret, known)
    return await to_thread.run_sync(authenticate, store, secret, known)


UserToken = Annotated[TokenRecord, Depends(get_user_token)]


async def get_admin_token(token: UserToken) -> TokenRecord:
    return require_role(token, Role.ADMIN)


AdminToken = Annotated[TokenRecord, Depends(get_admin_token)]


async def get_contributor_token(token: UserToken) -> TokenRecord:
    return require_role(token, Role.CONTRIBUTOR)


ContributorToken = Annotated[TokenRecord, Depends(get_contributor_token)]
