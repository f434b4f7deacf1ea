"""FastAPI dependencies as ``Annotated`` aliases: the server context, a database session, auth."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from server.context import ServerContext
from server.db.engine import writing_engine
from server.security import tokens_equal

_bearer = HTTPBearer(auto_error=False, description="the admin token")


def get_context(connection: HTTPConnection) -> ServerContext:
    """The process's context, for a request or a WebSocket alike (both are an HTTPConnection)."""
    ctx: ServerContext = connection.app.state.ctx
    return ctx


Ctx = Annotated[ServerContext, Depends(get_context)]


_WRITES = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def get_session(ctx: Ctx, request: Request) -> Iterator[Session]:
    # Requests that change things read first and then write: on SQLite their transactions
    # take the write lock when they begin (server.db.engine.writing_engine).
    bind = writing_engine(ctx.engine) if request.method in _WRITES else ctx.engine
    with ctx.sessions(bind=bind) as session:
        yield session


DbSession = Annotated[Session, Depends(get_session)]


def require_admin(
    ctx: Ctx, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Every route but health needs the admin bearer token (compared in constant time)."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing admin token",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not tokens_equal(credentials.credentials, ctx.admin.token):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "wrong admin token",
            headers={"WWW-Authenticate": "Bearer"},
        )


Admin = Depends(require_admin)
