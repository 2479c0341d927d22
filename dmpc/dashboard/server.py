"""``dmpc dashboard``: the web server (starlette on uvicorn) and its two entry points.

    main(scenario, config, ...)    a running building: joins its bus as an observer (feed.py)
    main_finished(path, ...)       a finished run directory or a record (sources.py)

Both serve the same page (``static/``: index.html, app.js, style.css and the vendored uPlot, all
from the package: nothing is fetched from the internet):

    GET /                  the page
    GET /static/...        its script, style and uPlot
    GET /events            server-sent events: a Snapshot, then an Update whenever something changed
    GET /api/snapshot      the Snapshot as JSON
    GET /api/detail/{j}    step j's StepDetail (predictions, CCA copies, residuals per iteration)
    GET /api/health        what the feed received and dropped, and each page's dropped updates

A run never waits for its dashboard: the bus callbacks only copy (feed.py), every page has a
bounded queue that drops its oldest update (hub.py), and the dashboard declares nothing the run's
processes wait for (no token, no queryable). A dashboard that dies, or a browser that stalls or
closes, costs the run nothing.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from contextlib import ExitStack
from importlib.resources import files

import uvicorn
import zenoh
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..bus import open_session
from ..messages import BusKeys
from ..messages.roles import dashboard_role
from ..runtime import declare_listeners, run_prefix
from ..scenarios.schema import Scenario
from .feed import BusFeed
from .hub import DEFAULT_BACKLOG, Hub
from .sources import open_finished
from .view import RunView, run_info

log = logging.getLogger("dmpc.dashboard")

STATIC = files("dmpc.dashboard") / "static"
KEEPALIVE_S = 15.0
"""A comment line on an idle event stream this often: proxies keep it open, and a page that is gone is noticed."""
DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765


def build_app(view: RunView, hub: Hub, feed: BusFeed | None = None) -> Starlette:
    """The dashboard's ASGI application over ``view`` (fed by ``feed`` when live)."""

    async def page(request: Request) -> Response:
        return FileResponse(str(STATIC / "index.html"), headers={"Cache-Control": "no-cache"})

    def snapshot_json() -> str:
        with view.lock:  # the fold thread changes what the snapshot refers to
            return view.snapshot().model_dump_json()

    async def snapshot(request: Request) -> Response:
        return Response(snapshot_json(), media_type="application/json")

    async def detail(request: Request) -> Response:
        step = request.path_params["step"]
        with view.lock:
            found = view.details.get(step)
            text = found.model_dump_json() if found is not None else None
        if text is None:
            return JSONResponse({"error": f"no detail of step {step}"}, status_code=404)
        return Response(text, media_type="application/json")

    async def health(request: Request) -> Response:
        with view.lock:
            steps = len(view.steps)
        return JSONResponse({"source": view.info.source, "steps": steps, "pages": hub.stats(), "bus": feed.stats() if feed else None})

    async def events(request: Request) -> Response:
        # subscribed before the snapshot is taken: an update made in between comes twice, which
        # the page shrugs off (updates are idempotent), rather than not at all
        subscription = hub.subscribe(asyncio.get_running_loop())
        first = snapshot_json()

        async def stream():
            try:
                yield _sse(first)
                while (batch := await subscription.next(KEEPALIVE_S)) is not None:
                    if not batch:
                        yield ": keepalive\n\n"
                    for text in batch:
                        yield _sse(text)
            finally:
                hub.unsubscribe(subscription)

        return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    return Starlette(
        routes=[
            Route("/", page),
            Route("/events", events),
            Route("/api/snapshot", snapshot),
            Route("/api/detail/{step:int}", detail),
            Route("/api/health", health),
            Mount("/static", StaticFiles(directory=str(STATIC)), name="static"),
        ]
    )


def _sse(text: str) -> str:
    """One server-sent event whose data is ``text`` (JSON: one line, no newline to escape)."""
    return f"data: {text}\n\n"


def listening_socket(host: str, port: int) -> socket.socket:
    """A bound, listening TCP socket (port 0: a free one): the address is known before serving."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(128)
    return sock


def url_of(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


class _Server(uvicorn.Server):
    """uvicorn's server, which ends the pages' event streams when it shuts down (they never end by
    themselves, and uvicorn waits for open connections before it stops)."""

    def __init__(self, config: uvicorn.Config, hub: Hub):
        super().__init__(config)
        self.hub = hub

    async def shutdown(self, sockets=None) -> None:
        self.hub.close()
        await super().shutdown(sockets)


def serve(app: Starlette, hub: Hub, sock: socket.socket) -> None:
    """Serve ``app`` on ``sock`` until Ctrl-C or SIGTERM (a dashboard stopped is no error: returns)."""
    config = uvicorn.Config(app, log_level="warning", access_log=False, timeout_graceful_shutdown=2, lifespan="off")
    try:
        _Server(config, hub).run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn raises the signal it caught again once it has shut down
        pass


def main(
    scenario: Scenario,
    config: zenoh.Config,
    run_id: str | None = None,
    planned_steps: int | None = None,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    backlog: int = DEFAULT_BACKLOG,
    announce=print,
    run_key: str | None = None,
) -> int:
    """Serve the live page of the run of ``scenario`` under ``run_id`` on the bus ``config`` reaches
    (with ``run_key``, only the coordinator's and the plant's messages signed with it)."""
    keys = BusKeys(run_prefix(scenario, run_id))
    view = RunView(run_info(scenario, "live", keys.prefix, None, planned_steps))
    hub = Hub(backlog)
    sock = listening_socket(host, port)
    with sock, open_session(config) as session, ExitStack() as stack:
        feed = stack.enter_context(BusFeed(keys, view, hub, run_key=run_key))
        # an observer's declarations only: subscribers and liveliness subscribers (no token: the
        # run's processes neither see nor wait for a dashboard)
        declare_listeners(stack, session, dashboard_role(keys), feed)
        announce(f"dashboard of {keys.prefix}: {url_of(sock)}")
        serve(build_app(view, hub, feed), hub, sock)
    return 0


def main_finished(path: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, announce=print) -> int:
    """Serve the page of a finished run directory or record at ``path``, with its time slider."""
    view = open_finished(path)
    hub = Hub()
    with listening_socket(host, port) as sock:
        announce(f"dashboard of {view.info.location} ({view.info.source}, {len(view.steps)} steps): {url_of(sock)}")
        serve(build_app(view, hub), hub, sock)
    return 0
