"""The live view's HTTP server: the page's files, ``/api/state``, the ``/events`` stream, the guards.

Why the standard library's ``http.server`` (``ThreadingHTTPServer``): the page has a handful
of viewers at most, SSE is plain HTTP/1.x writes that a thread per client does well, and it
needs no dependency (aiohttp and starlette/uvicorn are not installed here and would bring an
event loop that Zenoh's callback threads would have to cross into). Each client's thread
waits on the state's condition and sends what changed since *its* cursor, at most
``PUSH_HZ`` times a second, so a slow client gets bigger updates, not a growing queue.
The guards: only the Host names this view answers to (DNS rebinding), a cap on connections
and on event streams, and an idle timeout.

The page is three files shipped in the package (``flexstate_clients/static/``): no CDN, no
build step.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from .state import Cursor, LiveState

__all__ = ["make_server", "sse_event", "host_allowed", "PUSH_HZ", "HEARTBEAT_S", "MAX_CONNECTIONS",
           "MAX_STREAMS", "IDLE_TIMEOUT_S", "STATIC_FILES", "FAVICON"]

PUSH_HZ = 20              # most updates a second to one page
HEARTBEAT_S = 10.0        # an SSE comment when nothing changed, so proxies and the page see life
MAX_CONNECTIONS = 64      # HTTP connections (a thread each) at once; more are answered 503
MAX_STREAMS = 16          # of them event streams (open pages)
IDLE_TIMEOUT_S = 10.0     # a connection silent this long is closed (a page's stream writes every 10 s)
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/view.js": ("view.js", "text/javascript; charset=utf-8"),
                "/view.css": ("view.css", "text/css; charset=utf-8")}


# The tab's icon, here rather than in static/ (the package data lists html, js and css): a
# browser asks for /favicon.ico on every page load, and a 404 there was the page's one error.
FAVICON = (b'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 32"><rect width="32" height="32" '
           b'rx="6" fill="#1b1f27"/><path d="M4 24 L11 14 L17 19 L28 6" fill="none" stroke="#5aa9e6" '
           b'stroke-width="3" stroke-linecap="round" stroke-linejoin="round"/>'
           b'<circle cx="28" cy="6" r="3" fill="#f2c14e"/></svg>')


def sse_event(event: str, data: Any, event_id: int | None = None) -> bytes:
    """One Server-Sent Event: ``event:``, one ``data:`` line per line of the JSON text, a blank
    line. (JSON from ``json.dumps`` has no newline, but a field must never carry one raw.)"""
    text = data if isinstance(data, str) else json.dumps(data, separators=(",", ":"), allow_nan=False)
    lines = [f"event: {event}"]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    lines += [f"data: {line}" for line in text.split("\n")]
    return ("\n".join(lines) + "\n\n").encode("utf-8")


def _static(name: str) -> bytes:
    return resources.files("flexstate_clients").joinpath("static", name).read_bytes()


def host_allowed(header: str | None, names: set[str]) -> bool:
    """Whether a request's ``Host`` header names this view: an IP address (a page reached by
    its address cannot be a rebinding), ``localhost``, or one of ``names``. A name an
    attacker's DNS points at this host (DNS rebinding) is none of those."""
    if header is None:
        return True          # no browser sends a request without Host; curl and scripts may
    host = header.strip().lower()
    if host.startswith("["):
        host = host[1:].split("]", 1)[0]
    elif host.count(":") == 1:
        host = host.split(":", 1)[0]
    host = host.rstrip(".")
    if host == "localhost" or host.endswith(".localhost") or host in names:
        return True
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


class _BoundedServer(ThreadingHTTPServer):
    """A thread per connection, at most ``max_connections`` of them (1100 idle connections had
    made 1015 threads and left the page unreachable). When all are taken, a new connection
    closes the one that has been waiting longest for a request (an idle one: never a page's
    event stream or a request being answered) and takes its place; with none idle it is
    answered 503 and closed on the accepting thread."""

    daemon_threads = True
    request_queue_size = 128   # listen backlog: a burst of connects is not dropped to a 1 s SYN retry

    def __init__(self, address: tuple[str, int], handler: Any, max_connections: int) -> None:
        self.slots = threading.BoundedSemaphore(max_connections)
        self.idle: dict[Any, float] = {}     # connections waiting for their next request line
        self.idle_lock = threading.Lock()
        super().__init__(address, handler)

    def waiting(self, request: Any, idle: bool) -> None:
        with self.idle_lock:
            if idle:
                self.idle[request] = time.monotonic()
            else:
                self.idle.pop(request, None)

    def _evict_idle(self) -> bool:
        """Close the longest-idle connection (its thread's read ends, its slot comes back)."""
        with self.idle_lock:
            if not self.idle:
                return False
            oldest = min(self.idle, key=self.idle.__getitem__)
            del self.idle[oldest]
        try:
            oldest.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        return True

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.slots.acquire(blocking=False) and not (self._evict_idle() and self.slots.acquire(timeout=1.0)):
            body = b"flexstate view: too many connections, try again\n"
            try:
                request.setblocking(False)
                request.send(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
                             b"Retry-After: 1\r\nConnection: close\r\nContent-Length: "
                             + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.waiting(request, False)
            self.slots.release()


def make_server(state: LiveState, host: str, port: int, *, stopping: threading.Event | None = None,
                title: str = "flexstate view", allow_hosts: list[str] | None = None,
                max_connections: int = MAX_CONNECTIONS, max_streams: int = MAX_STREAMS,
                idle_timeout_s: float = IDLE_TIMEOUT_S) -> ThreadingHTTPServer:
    """The HTTP server of the page (``serve_forever`` it; ``shutdown`` ends it). It answers
    requests whose Host is ``host``, ``allow_hosts``, this machine's name, localhost or an IP
    address (421 otherwise); at most ``max_connections`` at once, ``max_streams`` of them
    event streams; a connection that sends nothing for ``idle_timeout_s`` is closed."""
    stopping = stopping or threading.Event()
    pages = {path: (_static(name), ctype) for path, (name, ctype) in STATIC_FILES.items()}
    pages["/favicon.ico"] = pages["/favicon.svg"] = (FAVICON, "image/svg+xml")
    names = {h.lower().rstrip(".") for h in [host, socket.gethostname(), *(allow_hosts or [])] if h}
    streams = threading.BoundedSemaphore(max_streams)

    class Handler(BaseHTTPRequestHandler):
        server_version = "flexstate-view"
        protocol_version = "HTTP/1.1"
        timeout = idle_timeout_s     # the socket's: a read (or a write to a page that stopped reading)

        def log_message(self, format: str, *args: Any) -> None:   # noqa: A002 - the stdlib's name
            pass   # one line per request would drown the terminal; errors show on the page

        def handle_one_request(self) -> None:
            # Idle (evictable) from now until its request line has come.
            self.server.waiting(self.connection, True)   # type: ignore[attr-defined]
            super().handle_one_request()

        def parse_request(self) -> bool:
            self.server.waiting(self.connection, False)  # type: ignore[attr-defined]
            return super().parse_request()

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:   # noqa: N802 - the stdlib's name
            path = self.path.split("?", 1)[0]
            if not host_allowed(self.headers.get("Host"), names):
                shown = (self.headers.get("Host") or "")[:100]
                self.close_connection = True
                self._send(421, (f"flexstate view: Host {shown!r} is not a name this view answers to (it "
                                 f"answers to {', '.join(sorted(names | {'localhost'}))} and IP addresses; "
                                 "DNS rebinding guard); start it with --allow-host NAME to add one\n").encode(),
                           "text/plain; charset=utf-8")
                return
            if path in pages:
                body, ctype = pages[path]
                self._send(200, body, ctype)
            elif path == "/api/state":
                self._send(200, state.to_json(state.snapshot()).encode(), "application/json")
            elif path == "/events":
                if not streams.acquire(blocking=False):
                    self.close_connection = True
                    self._send(503, b"flexstate view: too many pages open, try again\n", "text/plain; charset=utf-8")
                    return
                try:
                    self._events()
                finally:
                    streams.release()
            else:
                self._send(404, b"not found\n", "text/plain; charset=utf-8")

        def _events(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.close_connection = True
            cursor = Cursor()
            try:
                self.wfile.write(b"retry: 1000\n\n")
                self.wfile.write(sse_event("hello", {"title": title, "prefix": state.prefix}))
                self.wfile.flush()
                last_beat = time.monotonic()
                while not stopping.is_set():
                    state.wait(cursor, timeout=1.0)
                    update = state.update_since(cursor)
                    if update is not None:
                        self.wfile.write(sse_event("update", state.to_json(update)))
                        self.wfile.flush()
                        last_beat = time.monotonic()
                    elif time.monotonic() - last_beat >= HEARTBEAT_S:
                        self.wfile.write(b": keep-alive\n\n")
                        self.wfile.flush()
                        last_beat = time.monotonic()
                    stopping.wait(1.0 / PUSH_HZ)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                return   # the page went away

    return _BoundedServer((host, port), Handler, max_connections)
