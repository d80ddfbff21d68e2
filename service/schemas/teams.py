"""Team and API key schemas."""
from __future__ import annotations

from datetime import datetime
from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

from .common import ORMModel

__all__ = ["TeamPublic", "ApiKeyPublic", "ApiKeyCreate", "ApiKeyCreated", "ApiKeysPublic"]


class TeamPublic(ORMModel):
    id: int
    name: str
    created_at: datetime


class ApiKeyPublic(ORMModel):
    id: int
    prefix: str = Field(description="The first characters of the key, for recognising it.")
    label: Optional[str] = None
    created_at: datetime
    revoked_at: Optional[datetime] = None


class ApiKeysPublic(ORMModel):
    data: list[ApiKeyPublic]
    count: int


class ApiKeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: Optional[str] = Field(None, max_length=100, description="What the key is for.")


class ApiKeyCreated(ApiKeyPublic):
    key: str = Field(description="The new key. Shown only in this response: store it now.")
