"""The service's errors: each one names its HTTP status, and its message is the one-line reason."""
from __future__ import annotations

from ..exceptions import FabplaceError

__all__ = ["ServiceError", "BadRequest", "Unauthorized", "NotFound", "Conflict", "PayloadTooLarge",
           "UnsupportedMediaType", "Unavailable"]


class ServiceError(FabplaceError):
    """A request the service refuses; ``status`` is the HTTP status it answers with."""

    status = 500


class BadRequest(ServiceError, ValueError):
    """Malformed request: bad JSON, bad map name, undecodable image, malformed JSON frame (400)."""

    status = 400


class Unauthorized(ServiceError):
    """Missing or wrong bearer token (401)."""

    status = 401


class NotFound(ServiceError, KeyError):
    """Unknown map or frame (404)."""

    status = 404

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class Conflict(ServiceError):
    """The request disagrees with the map's stored settings, e.g. other settings for an existing
    map, or a JSON frame of a kind the map's models or settings cannot use (409)."""

    status = 409


class PayloadTooLarge(ServiceError):
    """Request body over the ``--max-body-mb`` bound (413)."""

    status = 413


class UnsupportedMediaType(ServiceError):
    """A frame body that is not ``image/png``, ``image/jpeg`` or ``application/json`` (415)."""

    status = 415


class Unavailable(ServiceError):
    """The map cannot answer now, e.g. its journal failed and it must be reopened (503)."""

    status = 503
