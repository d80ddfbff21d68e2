"""Health report schema."""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, Field

__all__ = ["DatabaseHealth", "RedisHealth", "HealthPublic"]


class DatabaseHealth(BaseModel):
    ok: bool = Field(description="Reachable and the schema is at the head revision.")
    dialect: str
    revision: Optional[str] = Field(None, description="Schema revision of the database.")
    head: str = Field(description="Schema revision this version of the service needs.")
    at_head: bool
    error: Optional[str] = None


class RedisHealth(BaseModel):
    configured: bool = Field(description="False: tasks run in-process (embedded default).")
    ok: Optional[bool] = None
    error: Optional[str] = None


class HealthPublic(BaseModel):
    """Without an API key only ``status``; with one, everything."""

    status: Literal["ok", "degraded"]
    version: Optional[str] = None
    database: Optional[DatabaseHealth] = None
    redis: Optional[RedisHealth] = None
