"""GET /api/health: the only route without a token."""

from fastapi import APIRouter

from server.api.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health")
def health() -> Health:
    return Health()
