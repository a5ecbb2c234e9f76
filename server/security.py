"""What the server does to every request before any route sees it, and to its own logs.

- `EdgeGuard` (pure ASGI middleware): the experimenter token of ``/api/*`` is checked
  from the headers before a byte of the body is read (a wrong or missing token costs
  the server nothing but the headers); request bodies are capped (413 at
  ``max_body_bytes``, from Content-Length or while streaming); every wrong token is
  answered only after a delay, with at most `failure_slots` such answers pending at once,
  so guessing runs at most slots/delay tries a second however many connections try
  (a client past `FailedAttempts.limit` a minute is told 429, still after the delay);
  the right token is never slowed or refused, so guessing cannot lock the experimenter
  out; every HTTP response gets the usual browser-hardening headers (no framing, a CSP,
  nosniff, no referrer).
- `RedactSecrets` (logging filter on uvicorn's loggers): participant link secrets and
  ``token=`` values never reach the access log or the error log.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import re
import time
from collections import deque
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

OPEN_API_PATHS = ("/api/health",)
"""/api paths anyone may call (the liveness probe)."""
OPEN_API_PREFIXES = ("/api/participant/",)
"""/api paths guarded by their own participant secret instead of the token."""

SECURITY_HEADERS: list[tuple[bytes, bytes]] = [
    (b"x-frame-options", b"DENY"),
    (
        b"content-security-policy",
        # Pages are plain same-origin files (web/); inline style attributes are used there.
        b"default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
        b"img-src 'self' data: blob:; media-src 'self' blob:; connect-src 'self'; "
        b"object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
    ),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
]


class FailedAttempts:
    """Failed token attempts per client address in a sliding window (for slowing guesses)."""

    def __init__(self, window_s: float = 60.0, limit: int = 20) -> None:
        self.window_s = window_s
        self.limit = limit
        self._by_client: dict[str, deque[float]] = {}

    def _recent(self, client: str, now: float) -> deque[float]:
        q = self._by_client.setdefault(client, deque())
        while q and now - q[0] > self.window_s:
            q.popleft()
        return q

    def blocked(self, client: str) -> bool:
        return len(self._recent(client, time.monotonic())) >= self.limit

    def record(self, client: str) -> int:
        now = time.monotonic()
        q = self._recent(client, now)
        q.append(now)
        if len(self._by_client) > 10_000:  # bound the table itself (many source addresses)
            for key in [k for k, v in self._by_client.items() if not v][:5000]:
                del self._by_client[key]
        return len(q)


class EdgeGuard:
    """ASGI middleware: token before body on /api/*, body size cap, security headers."""

    def __init__(
        self,
        app: ASGIApp,
        token: str,
        max_body_bytes: int = 1_000_000,
        failure_delay_s: float = 0.25,
        failures: FailedAttempts | None = None,
        failure_slots: int = 4,
    ) -> None:
        self.app = app
        self._token = token.encode()
        self.max_body_bytes = max_body_bytes
        self.failure_delay_s = failure_delay_s
        self.failures = failures or FailedAttempts()
        self.failure_slots = failure_slots
        self._slots: asyncio.Semaphore | None = None  # made on the server's event loop

    @staticmethod
    def _needs_token(path: str) -> bool:
        if not path.startswith("/api/") and path != "/api":
            return False
        return path not in OPEN_API_PATHS and not path.startswith(OPEN_API_PREFIXES)

    def token_ok(self, headers: list[tuple[bytes, bytes]]) -> bool:
        for name, value in headers:
            if name.lower() == b"authorization":
                if value[:7].lower() == b"bearer ":
                    return hmac.compare_digest(value[7:].strip(), self._token)
                return False
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *SECURITY_HEADERS]
            await send(message)

        headers = scope.get("headers", [])
        if self._needs_token(scope.get("path", "")):
            if not self.token_ok(headers):
                client = (scope.get("client") or ("?", 0))[0]
                blocked = self.failures.blocked(client)
                self.failures.record(client)
                if self._slots is None:
                    self._slots = asyncio.Semaphore(self.failure_slots)
                async with self._slots:  # bounds the guess rate over all connections
                    await asyncio.sleep(self.failure_delay_s)
                if blocked:
                    await _reply(send_with_headers, 429, "too many failed token attempts; wait")
                    return
                await _reply(
                    send_with_headers,
                    401,
                    "experimenter token missing or wrong (Authorization: Bearer <token>)",
                    [(b"www-authenticate", b"Bearer")],
                )
                return
        for name, value in headers:
            if name.lower() == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _reply(send_with_headers, 400, "bad Content-Length")
                    return
                if declared > self.max_body_bytes:
                    await _reply(send_with_headers, 413, self._too_large())
                    return
        received = 0
        started = refused = False

        async def capped_receive() -> Message:
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                # Chunked bodies have no Content-Length: count while streaming. The app sees
                # a disconnect (raising here would reach FastAPI's body parser as a 400).
                if received > self.max_body_bytes and not started:
                    refused = True
                    await _reply(send_with_headers, 413, self._too_large())
                    return {"type": "http.disconnect"}
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if refused:
                return  # the 413 went out already
            if message["type"] == "http.response.start":
                started = True
            await send_with_headers(message)

        await self.app(scope, capped_receive, tracking_send)

    def _too_large(self) -> str:
        return f"request body exceeds {self.max_body_bytes} bytes"


async def _reply(
    send: Send, status: int, detail: str, extra: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *(extra or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


# ---- logs ------------------------------------------------------------------------------------
_SECRET_PATH = re.compile(r"(/(?:p|api/participant|ws/participant)/)[^/?#\s\"']+")
_TOKEN_QUERY = re.compile(r"([?&](?:token|access_token)=)[^&#\s\"']*", re.IGNORECASE)
_BEARER = re.compile(r"(bearer\s+)[A-Za-z0-9._~+/=-]+", re.IGNORECASE)


def redact(text: str) -> str:
    """`text` with link secrets, ?token= values and Bearer tokens replaced by ``***``."""
    text = _SECRET_PATH.sub(r"\1***", text)
    text = _TOKEN_QUERY.sub(r"\1***", text)
    return _BEARER.sub(r"\1***", text)


class RedactSecrets(logging.Filter):
    """Rewrites each record's message with `redact` (uvicorn logs the request path, which
    holds a participant's secret, and for WebSockets logs it to its error logger too)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # a malformed record: leave it to the handler
            return True
        clean = redact(message)
        if clean == message:
            return True
        # Redact the arguments in place where that suffices: uvicorn's access formatter
        # unpacks record.args (client, method, path, version, status), so args=None there
        # turned every redacted access line into a "Logging error" traceback.
        if isinstance(record.args, tuple):
            args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
            try:
                ok = redact(str(record.msg)) == str(record.msg) and (
                    str(record.msg) % args == clean
                )
            except Exception:
                ok = False
            if ok:
                record.args = args
                return True
        record.msg, record.args = clean, None
        return True


REDACTED_LOGGERS = ("uvicorn.access", "uvicorn.error", "uvicorn", "orbit")


def install_log_redaction() -> None:
    """Add `RedactSecrets` to uvicorn's and the server's loggers (idempotent). Call it after
    uvicorn has configured logging (it replaces handlers, not logger filters)."""
    loggers = [logging.getLogger(name) for name in REDACTED_LOGGERS] + [logging.getLogger()]
    for logger in loggers:
        # On the logger (records logged there) and on its handlers (records propagated from
        # child loggers, which skip the parent's logger filters).
        for target in (logger, *logger.handlers):
            if not any(isinstance(f, RedactSecrets) for f in target.filters):
                target.addFilter(RedactSecrets())
