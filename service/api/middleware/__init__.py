"""Pure ASGI middleware (no BaseHTTPMiddleware, so client disconnects still reach the routes), one
module per job, composed by `guard.RequestGuard`:

- admission: before a body is read, the connection cap, the body limit (413) and the memory budget
  (503 `server_busy` with Retry-After), the last two from Content-Length;
- body: while it is read, the body limit again, the budget for a body without a length (charged as
  it streams) and the body-read timeout (408 `request_timeout`);
- lingering: an answer sent before the body was read waits for the rest of it (lingering close);
- draining: while the service drains, every answer says `Connection: close`;
- access_log: X-Request-ID on every answer, and one access-log line per request.

Responses are counted by route and status (the guard, into `Metrics`).
"""

from service.api.middleware.admission import BUSY_RETRY_AFTER_S, OVER_CAPACITY
from service.api.middleware.asgi import Exchange
from service.api.middleware.body import BodyReader
from service.api.middleware.guard import RequestGuard
from service.api.middleware.lingering import LINGER_IDLE_S, LINGER_S, discard_body, lingering

__all__ = [
    "BUSY_RETRY_AFTER_S",
    "LINGER_IDLE_S",
    "LINGER_S",
    "OVER_CAPACITY",
    "BodyReader",
    "Exchange",
    "RequestGuard",
    "discard_body",
    "lingering",
]
