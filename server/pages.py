"""What the training routes' HTML pages share: record ids in paths, the 404 page and its doc."""

from __future__ import annotations

import html
from typing import Annotated, Any

from fastapi import HTTPException
from fastapi import Path as FastAPIPath
from fastapi.responses import HTMLResponse

from app.training.progress import page

__all__ = ["PAGE_404", "RecordId", "not_found", "page", "page_not_found"]

#: A record id in a path (SQLite's integers are 64-bit).
RecordId = Annotated[int, FastAPIPath(ge=1, le=2**62, description="record id")]

#: The OpenAPI entry of a page's 404.
PAGE_404: dict[int | str, dict[str, Any]] = {404: {"description": "no such record (a page)"}}


def page_not_found(exc: Exception) -> HTMLResponse:
    """A 404 page whose text is the error's (it names the id)."""
    message = html.escape(str(exc))
    return HTMLResponse(page("not found", f"<h1>Not found</h1><p>{message}</p>"), status_code=404)


def not_found(exc: Exception) -> HTTPException:
    """A JSON 404 whose detail is the error's."""
    return HTTPException(status_code=404, detail=str(exc))
