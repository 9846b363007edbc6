"""The service's door: a bearer token for every route but the open ones, and a cap on bodies.

One pure ASGI middleware (streamed responses, the event streams included, pass through it
untouched), in front of every route:

- With a token configured (``SANEX_TOKEN``), a request needs ``Authorization: Bearer <token>``
  or the dashboard's cookie, which ``/ui/login`` sets once the token is typed in (a browser
  cannot send the header on a page load). Compared in constant time. Without either: 401, and
  a page load of the dashboard is sent to the login page. ``OPEN_PATHS`` stay open: the health
  check (for load balancers and compose) and what the login page itself needs.
- A request body above ``max_body_bytes`` (``SANEX_MAX_BODY_BYTES``) is a 413 before the route
  sees any of it: at once from its Content-Length, or, for a chunked body, as soon as its
  chunks pass the cap (held in memory until then, so never more than the cap).

A refused request reaches no route, so it writes nothing.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import quote

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

COOKIE = "sanex_token"
LOGIN_PATH = "/ui/login"
OPEN_PATHS = ("/health", LOGIN_PATH, "/favicon.ico")
OPEN_PREFIXES = ("/ui/static/",)  # the dashboard's own scripts and styles: nothing secret


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the service on this machine (a name other than localhost
    may resolve anywhere, so it counts as beyond)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bearer(headers: dict[bytes, bytes]) -> bytes | None:
    """The token a request carries: its Authorization header's, else the dashboard cookie's."""
    scheme, _, credentials = headers.get(b"authorization", b"").partition(b" ")
    if scheme.lower() == b"bearer" and credentials:
        return credentials.strip()
    for pair in headers.get(b"cookie", b"").split(b";"):
        name, _, value = pair.strip().partition(b"=")
        if name == COOKIE.encode() and value:
            return value
    return None


def token_matches(given: bytes | None, token: str) -> bool:
    return given is not None and hmac.compare_digest(given, token.encode())


class Guard:
    def __init__(self, app: ASGIApp, token: str | None, max_body_bytes: int) -> None:
        self.app, self.token, self.max_body_bytes = app, token, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        path = scope["path"]
        if self.token is not None and not self._open(path) and not token_matches(bearer(headers), self.token):
            await self._refuse_unauthenticated(scope, headers, send)
            return
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_body_bytes:
            await self._too_large(send)
            return
        if length is None and headers.get(b"transfer-encoding", b"").lower() == b"chunked":
            receive = await self._bounded(receive)
            if receive is None:
                await self._too_large(send)
                return
        await self.app(scope, receive, send)

    @staticmethod
    def _open(path: str) -> bool:
        return path in OPEN_PATHS or path.startswith(OPEN_PREFIXES)

    async def _bounded(self, receive: Receive) -> Receive | None:
        """A chunked body read up to the cap and replayed to the route; None above the cap."""
        messages, size = [], 0
        while True:
            message = await receive()
            messages.append(message)
            size += len(message.get("body", b""))
            if size > self.max_body_bytes:
                return None
            if message["type"] != "http.request" or not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        return replay

    async def _refuse_unauthenticated(self, scope: Scope, headers: dict[bytes, bytes], send: Send) -> None:
        page_load = scope["method"] == "GET" and b"text/html" in headers.get(b"accept", b"")
        if page_load:  # a person at the dashboard: to the login page, and back here after it
            target = scope["path"] + (f"?{scope['query_string'].decode()}" if scope["query_string"] else "")
            location = f"{LOGIN_PATH}?next={quote(target, safe='')}"
            await _respond(send, 303, b"", [(b"location", location.encode())])
            return
        detail = "a token is required: send Authorization: Bearer <the service's SANEX_TOKEN>"
        await _respond(send, 401, json.dumps({"detail": detail}).encode(), [(b"www-authenticate", b"Bearer")])

    async def _too_large(self, send: Send) -> None:
        detail = f"the request body is above SANEX_MAX_BODY_BYTES ({self.max_body_bytes} bytes)"
        await _respond(send, 413, json.dumps({"detail": detail}).encode(), [])


async def _respond(send: Send, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    content_type = [(b"content-type", b"application/json")] if body else []
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [*content_type, (b"content-length", str(len(body)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": body})
