"""The calling team and its API keys (``/v1/teams/me``). Teams are created with the
``dfsm team create`` command, not over HTTP."""
from __future__ import annotations

from fastapi import APIRouter, Request, status

from ..store import repository as repo
from ..deps import CurrentTeam, IdPath, INT32_MAX, SessionDep, SettingsDep
from ..schemas.common import ErrorPublic
from ..schemas.teams import ApiKeyCreate, ApiKeyCreated, ApiKeyPublic, ApiKeysPublic, TeamPublic

router = APIRouter(prefix="/teams", tags=["teams"], responses={401: {"model": ErrorPublic}})


@router.get("/me", response_model=TeamPublic)
def read_my_team(team: CurrentTeam) -> TeamPublic:
    """The team the API key belongs to."""
    return TeamPublic.model_validate(team)


@router.get("/me/keys", response_model=ApiKeysPublic)
def list_my_keys(team: CurrentTeam, session: SessionDep) -> ApiKeysPublic:
    """The team's API keys (prefixes only: keys are never stored)."""
    rows = repo.list_api_keys(session, team.id)
    return ApiKeysPublic(data=[ApiKeyPublic.model_validate(r) for r in rows], count=len(rows))


@router.post("/me/keys", response_model=ApiKeyCreated, status_code=status.HTTP_201_CREATED)
def create_my_key(body: ApiKeyCreate, team: CurrentTeam, session: SessionDep, settings: SettingsDep) -> ApiKeyCreated:
    """Issue another key for the team; the response is the only time the key is shown."""
    row, key = repo.create_api_key(session, team.id, settings.pepper(), label=body.label)
    session.commit()
    return ApiKeyCreated.model_validate({**ApiKeyPublic.model_validate(row).model_dump(), "key": key})


@router.delete("/me/keys/{key_id}", response_model=ApiKeyPublic, responses={404: {"model": ErrorPublic}})
def revoke_my_key(key_id: IdPath, team: CurrentTeam, session: SessionDep, request: Request) -> ApiKeyPublic:
    """Revoke one of the team's keys (404 `API key not found` for another team's key). Refused
    at once by this API process; by the others within ``DFSM_KEY_CACHE_S`` seconds."""
    row = repo.revoke_api_key(session, team.id, key_id)
    session.commit()
    cache = getattr(request.app.state, "key_cache", None)
    if cache is not None:
        cache.clear()
    return ApiKeyPublic.model_validate(row)
