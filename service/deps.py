"""Dependencies of the API's routes: the caller's key and the store."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.config import Settings
from service.store import ApiKey, JobStore

_bearer = HTTPBearer(auto_error=False, description="an API key from `lowdim keys create`")


def get_store(request: Request) -> JobStore:
    store: JobStore = request.app.state.store
    return store


def get_app_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def current_key(
    store: Annotated[JobStore, Depends(get_store)],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> ApiKey:
    from service.api import ProblemError

    challenge = {"WWW-Authenticate": 'Bearer realm="lowdim"'}
    if credentials is None:
        raise ProblemError(401, "Unauthorized", "send Authorization: Bearer <api key>", challenge)
    key = store.authenticate(credentials.credentials)
    if key is None:
        raise ProblemError(401, "Unauthorized", "unknown or revoked API key", challenge)
    return key


Store = Annotated[JobStore, Depends(get_store)]
AppSettings = Annotated[Settings, Depends(get_app_settings)]
Caller = Annotated[ApiKey, Depends(current_key)]
