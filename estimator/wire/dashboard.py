"""``slamcal dashboard``: a live web page of one robot or a fleet, over Zenoh.

A process of its own: it subscribes under a prefix pattern (``--prefix
'fleet/*'``) to what each daemon publishes and to its inputs
(``estimator.wire.fleet`` says which keys and what it keeps), and serves a
page that a WebSocket keeps up to date. It only subscribes: it never queries
a daemon (the map's late-joiner history, the one exception, is answered by
Zenoh's publication cache, not by the daemon's threads), never publishes, and
its Zenoh callbacks only decode and store, so any number of dashboards cost a
daemon one more subscriber each and nothing else.

HTTP and WebSocket are aiohttp's (one library, asyncio, no build step); the
page is plain HTML, JavaScript and canvas in ``dashboard_page/``, served from
the package, no internet needed.

Safe by default:

- it binds to loopback (``--http 127.0.0.1:8080``) unless told otherwise;
- a bind address that is not loopback needs ``--token`` (or the
  ``SLAMCAL_DASHBOARD_TOKEN`` environment variable); every request then
  carries it (``Authorization: Bearer T``, ``?token=T`` or the cookie the
  page gets when opened with ``?token=T``), or gets HTTP 401, the WebSocket
  handshake included;
- without a token, on loopback, requests must name a loopback host (``Host``:
  no DNS rebinding), and a WebSocket whose ``Origin`` is another site is
  refused (403): a web page elsewhere cannot read the robot;
- read-only: GET only, nothing on the page controls a robot; the one message
  a page sends on its WebSocket says which robot it views.

Server to page, JSON text frames: ``fleet`` (one summary per robot, at most
every ``PUSH_PERIOD`` s when something changed, at least every second),
``robot`` (the viewed robot's ``Fleet.detail``: only new trajectory and drift
points after the first, the status only when a new one came) and ``map`` (its occupancy grid, when it changes).
Page to server: ``{"type": "view", "prefix": P}`` (``null``: the overview).
``GET /api/fleet`` is the same state as one JSON document.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import ipaddress
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import zenoh
import zenoh.ext
from aiohttp import WSMsgType, web

from estimator.core.plain import to_plain
from estimator.errors import ConfigError
from estimator.wire import zenoh_io as zio
from estimator.wire.common import config_from_args, install_stop_handlers
from estimator.wire.fleet import KINDS, MAP, Fleet

log = logging.getLogger(__name__)

PUSH_PERIOD = 0.1  # s between pushes to a page (the most it waits to show a change)
REFRESH_PERIOD = 1.0  # s: a page gets the fleet and its robot at least this often (ages move on)
TOKEN_ENV = "SLAMCAL_DASHBOARD_TOKEN"
PAGE_FILES = {  # served name -> content type (the page's files in estimator/wire/dashboard_page/)
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
LOOPBACK_NAMES = ("localhost",)


# ---------------------------------------------------------------------- options


@dataclass(frozen=True)
class DashboardOptions:
    """Where the page is served and who may read it.

    Attributes:
        host: the HTTP bind address.
        port: the HTTP port (0: any free one).
        token: the token every request must carry (None: none asked, loopback only).
        pattern: the prefix pattern the robots live under.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None
    pattern: str = "slamcal"

    def __post_init__(self) -> None:
        if self.token is not None and not self.token:
            raise ConfigError("--token: must not be empty")
        if not is_loopback(self.host) and self.token is None:
            raise ConfigError(f"--http {self.host}:{self.port}: a non-loopback address serves the robots to the "
                              f"network: give --token T (or {TOKEN_ENV}) so that every request must carry it")


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``; False for any other address or name (``0.0.0.0`` too)."""
    name = host.strip("[]")
    if name.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def parse_http(text: str) -> tuple[str, int]:
    """``ADDR:PORT`` (``[::1]:8080`` for IPv6) as (host, port).

    Raises:
        ConfigError: no port, a port out of range, an empty address.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--http {text!r}: expected ADDR:PORT, e.g. 127.0.0.1:8080")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"--http {text!r}: the port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--http {text!r}: the port must be 0 to 65535")
    host = host.strip("[]")
    if not host:
        raise ConfigError(f"--http {text!r}: empty address")
    return host, port


def check_pattern(pattern: str) -> str:
    """A prefix pattern (a Zenoh key expression, wildcards allowed: ``fleet/*``, ``**``), checked.

    Raises:
        ConfigError: empty, a leading or trailing '/', or not a key expression.
    """
    if not pattern or pattern.startswith("/") or pattern.endswith("/"):
        raise ConfigError(f"--prefix {pattern!r}: expected a Zenoh key expression such as fleet/* or robots/pepper1 "
                          "(no leading or trailing '/')")
    try:
        for kind in KINDS:
            zenoh.KeyExpr(f"{pattern}/{kind}")
    except zenoh.ZError as exc:
        raise ConfigError(f"--prefix {pattern!r}: not a valid Zenoh key expression: "
                          f"{' '.join(str(exc).split())[:120]}") from None
    return pattern


# ---------------------------------------------------------------------- Zenoh side


class Listener:
    """The dashboard's subscribers: every kind of ``fleet.KINDS`` under the pattern, into a ``Fleet``.

    Plain subscribers, but for the map (latched by the daemon): an advanced
    subscriber with history, so that a map published before the dashboard
    started is shown too.
    """

    def __init__(self, zsession: zenoh.Session, pattern: str, fleet: Fleet) -> None:
        self.fleet = fleet
        self.subscribers: list[Any] = []
        try:
            for kind in KINDS:
                key = f"{pattern}/{kind}"
                callback = self._callback(kind)
                if kind == MAP:
                    sub = zenoh.ext.declare_advanced_subscriber(
                        zsession, key, callback,
                        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1))
                else:
                    sub = zsession.declare_subscriber(key, callback)
                self.subscribers.append(sub)
        except Exception:
            self.close()
            raise

    def _callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        fleet = self.fleet

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
                fleet.on_sample(str(sample.key_expr), sample.payload.to_bytes(), attachment, kind)
            except Exception:  # noqa: BLE001 - never raise on Zenoh's thread
                log.exception("dashboard: a sample on %s", sample.key_expr)

        return on_sample

    def close(self) -> None:
        """Undeclare every subscriber."""
        zio.close_quietly(*self.subscribers)
        self.subscribers = []


# ---------------------------------------------------------------------- HTTP side


def page_files() -> dict[str, bytes]:
    """The page's files, from the package."""
    folder = resources.files("estimator.wire").joinpath("dashboard_page")
    return {name: folder.joinpath(name).read_bytes() for name in PAGE_FILES}


def _cookie_name(port: int) -> str:
    return f"slamcal_dashboard_{port}"


def _host_name(host_header: str) -> str:
    """The host of a ``Host`` header (``[::1]:8080`` -> ``::1``)."""
    if host_header.startswith("["):
        return host_header[1:].partition("]")[0]
    return host_header.rpartition(":")[0] if host_header.count(":") == 1 else host_header


@dataclass
class _Page:
    """One WebSocket client: what it views and what it has been sent."""

    view: str | None = None
    fleet_mark: tuple[int, dict[str, int]] | None = None
    fleet_sent: float = 0.0
    robot_version: int | None = None
    robot_sent: float = 0.0
    track: tuple[int, int] | None = None  # (epoch, last point id) sent
    drift: int | None = None  # last drift point id sent
    status_version: int | None = None  # the robot's status version sent
    grid_version: int | None = None
    changed: asyncio.Event = field(default_factory=asyncio.Event)


def make_app(fleet: Fleet, options: DashboardOptions, files: dict[str, bytes] | None = None) -> web.Application:
    """The aiohttp application: the page, its WebSocket, ``/api/fleet``; the checks of the module docstring."""
    files = files if files is not None else page_files()
    cookie = _cookie_name(options.port)
    token = options.token
    check_host = token is None  # on loopback without a token: only loopback names in Host

    def token_of(request: web.Request) -> str | None:
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            return auth[len("Bearer "):].strip()
        return request.query.get("token") or request.cookies.get(cookie)

    @web.middleware
    async def guard(request: web.Request, handler: Callable[[web.Request], Any]) -> web.StreamResponse:
        if token is not None:
            given = token_of(request)
            if given is None or not hmac.compare_digest(given.encode(), token.encode()):
                return web.Response(status=401, text="401: this dashboard needs its token (?token=T)\n",
                                    headers={"WWW-Authenticate": 'Bearer realm="slamcal dashboard"'})
        elif check_host and not is_loopback(_host_name(request.host)):
            return web.Response(status=403, text="403: a loopback dashboard answers loopback host names only\n")
        origin = request.headers.get("Origin")
        if origin is not None and request.path == "/ws" and urlsplit(origin).netloc != request.host:
            return web.Response(status=403, text="403: the WebSocket is for this dashboard's own page\n")
        response = await handler(request)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("Cache-Control", "no-store")
        return response

    async def index(request: web.Request) -> web.Response:
        response = web.Response(body=files["index.html"], content_type="text/html", charset="utf-8")
        response.headers["Content-Security-Policy"] = (
            "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
            f"connect-src 'self' ws://{request.host} wss://{request.host}; frame-ancestors 'none'; base-uri 'none'")
        if token is not None and request.query.get("token"):
            response.set_cookie(cookie, token, httponly=True, samesite="Strict", path="/")
        return response

    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in PAGE_FILES or name == "index.html":
            raise web.HTTPNotFound()
        return web.Response(body=files[name], headers={"Content-Type": PAGE_FILES[name]})

    async def api_fleet(request: web.Request) -> web.Response:
        return web.Response(text=_dumps(fleet.snapshot()), content_type="application/json")

    async def websocket(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=4096)
        await ws.prepare(request)
        page = _Page()
        pusher = asyncio.create_task(_push(ws, page, fleet))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    doc = json.loads(msg.data)
                except json.JSONDecodeError:
                    continue
                if isinstance(doc, dict) and doc.get("type") == "view":
                    prefix = doc.get("prefix")
                    page.view = prefix if isinstance(prefix, str) else None
                    page.robot_version = page.track = page.drift = page.grid_version = page.status_version = None
                    page.changed.set()
        finally:
            pusher.cancel()
            await asyncio.gather(pusher, return_exceptions=True)
        return ws

    app = web.Application(middlewares=[guard])
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/fleet", api_fleet)
    app.router.add_get("/ws", websocket)
    return app


def _dumps(doc: Any) -> str:
    """JSON text for a page (JSON has no NaN: any left become null)."""
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except (ValueError, TypeError):
        return json.dumps(to_plain(doc, nonfinite_as_none=True), separators=(",", ":"), allow_nan=False)


async def _push(ws: web.WebSocketResponse, page: _Page, fleet: Fleet) -> None:
    """Send a page what changed, every ``PUSH_PERIOD`` s (or at once when it picks another robot)."""
    await ws.send_str(_dumps({"type": "hello", "push_period_s": PUSH_PERIOD}))
    while not ws.closed:
        now = time.monotonic()
        mark = fleet.versions()
        if mark != page.fleet_mark or now - page.fleet_sent >= REFRESH_PERIOD:
            await ws.send_str(_dumps({"type": "fleet", "robots": fleet.summaries(), "now": time.time()}))
            page.fleet_mark, page.fleet_sent = mark, now
        view = page.view
        version = mark[1].get(view) if view is not None else None
        if view is not None and version is not None and (
                version != page.robot_version or now - page.robot_sent >= REFRESH_PERIOD):
            detail = fleet.detail(view, page.track, page.drift, page.status_version)
            if detail is not None:
                page.status_version = detail["status_version"]
                track, drift = detail["track"], detail["drift"]
                if track["points"]:
                    page.track = (track["epoch"], track["points"][-1][0])
                elif track["reset"]:
                    page.track = (track["epoch"], -1)
                if drift["points"]:
                    page.drift = drift["points"][-1][0]
                elif drift["reset"]:
                    page.drift = -1
                await ws.send_str(_dumps({"type": "robot", "detail": detail}))
                page.robot_version, page.robot_sent = version, now
                grid = detail.get("grid")
                if grid is not None and grid["version"] != page.grid_version:
                    payload = fleet.grid_payload(view)
                    if payload is not None:
                        await ws.send_str(_dumps({"type": "map", "prefix": view, "grid": payload}))
                        page.grid_version = payload["version"]
        page.changed.clear()
        try:
            await asyncio.wait_for(page.changed.wait(), PUSH_PERIOD)
        except TimeoutError:
            pass


def serve(fleet: Fleet, options: DashboardOptions, stop: threading.Event,
          on_ready: Callable[[str], None] | None = None) -> None:
    """Serve the page until ``stop`` is set (in this thread, with its own event loop).

    Args:
        fleet: what the page shows (fed by a ``Listener``).
        options: where to serve and the token.
        stop: set it to stop.
        on_ready: called with the page's URL once it listens.

    Raises:
        ConfigError: the address cannot be bound.
    """
    asyncio.run(_serve(fleet, options, stop, on_ready))


async def _serve(fleet: Fleet, options: DashboardOptions, stop: threading.Event,
                 on_ready: Callable[[str], None] | None) -> None:
    runner = web.AppRunner(make_app(fleet, options), access_log=None, handle_signals=False, shutdown_timeout=1.0)
    await runner.setup()
    try:
        site = web.TCPSite(runner, options.host, options.port)
        try:
            await site.start()
        except OSError as exc:
            raise ConfigError(f"--http {options.host}:{options.port}: cannot listen: {exc.strerror or exc}") from None
        port = options.port
        server = getattr(site, "_server", None)
        if server is not None and server.sockets:
            port = server.sockets[0].getsockname()[1]
        host = f"[{options.host}]" if ":" in options.host else options.host
        if on_ready is not None:
            on_ready(f"http://{host}:{port}/")
        while not stop.is_set():
            await asyncio.sleep(0.1)
    finally:
        await runner.cleanup()


# ---------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal dashboard``."""
    parser.add_argument("--config", type=Path, help="slamcal config (daemon.prefix, zenoh section)")
    parser.add_argument("--prefix", metavar="PATTERN",
                        help="where the robots live: a prefix or a pattern, e.g. robots/pepper1, 'fleet/*', '**' "
                             "(default: the config's daemon.prefix, 'slamcal')")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to listen on, for daemons to connect to (repeatable)")
    parser.add_argument("--no-multicast", action="store_true",
                        help="no multicast scouting (only the explicit endpoints)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="a Zenoh JSON5 config file (TLS, authentication, router), loaded first; the zenoh "
                             "section and --connect / --listen go on top (default: zenoh.config_file)")
    parser.add_argument("--http", default="127.0.0.1:8080", metavar="ADDR:PORT",
                        help="where to serve the page (default 127.0.0.1:8080: this machine only; another address "
                             "needs --token)")
    parser.add_argument("--token", default=None, metavar="T",
                        help=f"every request must carry this token (default: ${TOKEN_ENV}); open the page as "
                             "http://ADDR:PORT/?token=T")


def main(args: argparse.Namespace) -> int:
    """``slamcal dashboard``."""
    config = config_from_args(args)
    pattern = check_pattern(args.prefix if args.prefix is not None else config.daemon.prefix)
    host, port = parse_http(args.http)
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    options = DashboardOptions(host=host, port=port, token=token, pattern=pattern)
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = zio.open_session(config.zenoh, args.connect, args.listen)
    fleet = Fleet()
    listener = None
    try:
        listener = Listener(zsession, pattern, fleet)

        def ready(url: str) -> None:
            how = " (add ?token=<your token>)" if token else ""
            print(f"slamcal dashboard: robots under {pattern}/ on {url}{how}", flush=True)

        serve(fleet, options, stop, ready)
    finally:
        if listener is not None:
            listener.close()
        zio.close_quietly(zsession)
    return 0


__all__ = ["DashboardOptions", "Listener", "add_arguments", "check_pattern", "is_loopback", "main", "make_app",
           "parse_http", "serve"]
