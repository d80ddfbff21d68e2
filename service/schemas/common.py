"""Shared schema pieces."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from ..problems import Problem

__all__ = ["ErrorPublic", "ORMModel", "INT32_MAX", "Problem"]


class ORMModel(BaseModel):
    """Base of the ``XPublic`` schemas: built from ORM rows."""

    model_config = ConfigDict(from_attributes=True)


#: Every error answer: RFC 9457 problem details (:class:`service.problems.Problem`).
ErrorPublic = Problem

#: The largest value of the database's integer columns (ids, indexes, cursors): a larger
#: integer parameter is refused with a 422 before any query.
INT32_MAX = 2**31 - 1
