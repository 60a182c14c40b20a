"""The review server: the page, its assets and a small JSON API on 127.0.0.1, one thread per request.

    GET  /                          the page (``assets/index.html``); /assets/<file> its script and style
    GET  /api/state                 the queue, the review counts, kappa, who is annotating, class colours
    GET  /api/episode?id=E          one failed episode: g, classes, gripper, subtasks, frames, annotations
    GET  /api/frame?camera=C&episode=E&step=S   one stored frame, as stored (JPEG / PNG), never re-encoded
    POST /api/annotate {episode, start, end, class, note}    add an annotation   -> {episode, state}
    POST /api/remove   {id}                                  remove one          -> {episode, state}
    POST /api/accept   {episode}  /  /api/reopen {episode}   accept as is / undo -> {episode, state}

Every write goes through ``carf_data.annotate`` (the same rules as `carf annotate`, under the writers'
lock) and is on disk before the answer is sent, so closing the tab or killing the server loses no
saved mark. A refused write answers 400 with ``{"error": "<the one line>"}`` and writes nothing.
Reads open the dataset afresh, so a `carf annotate` beside the page shows on its next request.

Only 127.0.0.1 is served; a request whose Host is not this address (DNS rebinding) or a POST that is
not ``application/json`` (a form of another site) is refused, since the page writes to the dataset.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from carf_data.annotate import annotations, reviews
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.review import data, queue, summary
from carf_data.review.config import DEFAULTS, ReviewConfig

ASSETS = {"index.html": "text/html; charset=utf-8", "review.js": "text/javascript; charset=utf-8",
          "review.css": "text/css; charset=utf-8"}


class Review:
    """What the server knows: the dataset, its scored failed episodes (read once), who annotates, a cache of frames."""

    def __init__(self, path: Path, author: str | None = None, cfg: ReviewConfig = DEFAULTS):
        self.path = Path(path)
        self.cfg = cfg
        self.author = author or annotations.default_author()
        ds = Dataset.open(self.path)
        self.scored = data.load(ds)
        self._cache_size = cfg.frame_cache_episodes * max(1, len(ds.cameras()))
        self._frames: OrderedDict[tuple[str, str], dict] = OrderedDict()
        self._frames_lock = threading.Lock()

    def dataset(self) -> Dataset:
        return Dataset.open(self.path)  # afresh: another writer may have published since

    def state(self, ds: Dataset | None = None) -> dict:
        from carf_data.view.colors import CLASS_COLORS, FAILURE_COLOR, GRIPPER_COLOR  # the viewer's colours

        ds = ds or self.dataset()
        ann = annotations.read(ds)
        status = reviews.status(ds, ann)
        q = queue.order(self.scored, status, self.cfg)
        return {"dataset": str(self.path), "author": self.author, "classes": list(S.ANNOTATION_CLASSES),
                "colors": {c: "#{:02x}{:02x}{:02x}".format(*v) for c, v in
                           {**CLASS_COLORS, "failure": FAILURE_COLOR, "gripper": GRIPPER_COLOR}.items()},
                "queue": q.to_dicts(), "counts": reviews.counts_of(status),
                "agreement": summary.agreement_now(self.scored, ann), "score_stale": ds.is_stale("score")}

    def episode(self, episode_id: str, ds: Dataset | None = None) -> dict:
        ds = ds or self.dataset()
        out = data.episode(ds, self.scored, episode_id, annotations.read(ds))
        out["status"] = reviews.status(ds).filter(_is(episode_id))[reviews.STATUS].to_list()[0]
        return out

    def frame(self, camera: str, episode_id: str, step: int) -> tuple[str, bytes]:
        key = (camera, episode_id)
        with self._frames_lock:  # one read per episode and camera, however many frames the page asks for at once
            cached = self._frames.get(key)
            if cached is None:
                cached = self._frames[key] = data.frames(self.dataset(), camera, episode_id)
                while len(self._frames) > self._cache_size:
                    self._frames.popitem(last=False)
            self._frames.move_to_end(key)
        if step not in cached:
            raise CarfError(f"no frame at step {step}", episode=episode_id, hint="ask for a step the episode lists")
        return cached[step]

    # ---- writes: each answers with the episode and the state as they are now --------------------
    def _after(self, episode_id: str) -> dict:
        ds = self.dataset()
        return {"episode": self.episode(episode_id, ds), "state": self.state(ds)}

    def annotate(self, body: dict) -> dict:
        eid = _text(body, "episode")
        start, end = _int(body, "start"), _int(body, "end")
        annotations.add(self.dataset(), eid, start, end, _text(body, "class"), note=body.get("note") or None,
                        author=self.author)
        return self._after(eid)

    def remove(self, body: dict) -> dict:
        gone = annotations.remove(self.dataset(), [_int(body, "id")])
        return self._after(gone[S.EPISODE_ID][0])

    def accept(self, body: dict) -> dict:
        eid = _text(body, "episode")
        reviews.accept(self.dataset(), eid, author=self.author)
        return self._after(eid)

    def reopen(self, body: dict) -> dict:
        eid = _text(body, "episode")
        reviews.reopen(self.dataset(), eid)
        return self._after(eid)


def _is(episode_id: str):
    import polars as pl

    return pl.col(S.EPISODE_ID) == episode_id


def _text(body: dict, key: str) -> str:
    v = body.get(key)
    if not isinstance(v, str) or not v:
        raise CarfError(f"the request has no {key}", hint="reload the page")
    return v


def _step(text: str | None) -> int:
    if text is None or not text.isdigit():
        raise CarfError(f"step {text!r} is not a step number", hint="reload the page")
    return int(text)


def _int(body: dict, key: str) -> int:
    v = body.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise CarfError(f"{key} {v!r} is not a step number", hint="reload the page")
    return v


class _Handler(BaseHTTPRequestHandler):
    review: Review  # set on the subclass made by ``make_server``
    allowed_hosts: set[str]
    POSTS = {"/api/annotate": "annotate", "/api/remove": "remove", "/api/accept": "accept", "/api/reopen": "reopen"}

    def log_message(self, format, *args):  # noqa: A002  (quiet: the CLI prints what matters)
        pass

    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj, default=str).encode(), "application/json")

    def _host_ok(self) -> bool:
        if self.headers.get("Host") in self.allowed_hosts:
            return True
        self._json({"error": "refused: the review page is served to 127.0.0.1 only"}, HTTPStatus.FORBIDDEN)
        return False

    def _answer(self, fn) -> None:
        try:
            out = fn()
        except CarfError as e:
            self._json({"error": str(e)}, HTTPStatus.BAD_REQUEST)
            return
        except Exception as e:  # noqa: BLE001  (the page shows one line; the server keeps serving)
            self._json({"error": f"internal error: {type(e).__name__}: {e}"}, HTTPStatus.INTERNAL_SERVER_ERROR)
            return
        if isinstance(out, tuple):
            self._send(200, out[1], out[0], cache=True)
        else:
            self._json(out)

    def do_GET(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        url = urlsplit(self.path)
        q = {k: v[0] for k, v in parse_qs(url.query).items()}
        route = url.path
        if route in ("/", "/index.html"):
            route = "/assets/index.html"
        if route.startswith("/assets/"):
            name = route[len("/assets/"):]
            if name not in ASSETS:
                self._json({"error": f"no asset {name!r}"}, HTTPStatus.NOT_FOUND)
                return
            body = resources.files("carf_data.review").joinpath("assets", name).read_bytes()
            self._send(200, body, ASSETS[name])
        elif route == "/api/state":
            self._answer(self.review.state)
        elif route == "/api/episode":
            self._answer(lambda: self.review.episode(q.get("id", "")))
        elif route == "/api/frame":
            self._answer(lambda: self.review.frame(q.get("camera", ""), q.get("episode", ""), _step(q.get("step"))))
        else:
            self._json({"error": f"no page {url.path!r}"}, HTTPStatus.NOT_FOUND)

    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        name = self.POSTS.get(urlsplit(self.path).path)
        if name is None:
            self._json({"error": f"no action {self.path!r}"}, HTTPStatus.NOT_FOUND)
            return
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            self._json({"error": "refused: send JSON"}, HTTPStatus.UNSUPPORTED_MEDIA_TYPE)
            return
        n = int(self.headers.get("Content-Length") or 0)
        try:
            body = json.loads(self.rfile.read(n) or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError):
            self._json({"error": "the request is not JSON"}, HTTPStatus.BAD_REQUEST)
            return
        if not isinstance(body, dict):
            self._json({"error": "the request is not a JSON object"}, HTTPStatus.BAD_REQUEST)
            return
        self._answer(lambda: getattr(self.review, name)(body))


class ReviewServer(ThreadingHTTPServer):
    daemon_threads = True

    @property
    def url(self) -> str:
        return f"http://{self.server_address[0]}:{self.server_address[1]}/"


def make_server(review: Review) -> ReviewServer:
    """Bind the review server to 127.0.0.1 (``cfg.port``; 0: any free port); call ``serve_forever()`` on it."""
    import errno

    handler = type("Handler", (_Handler,), {"review": review, "allowed_hosts": set()})
    try:
        server = ReviewServer((review.cfg.host, review.cfg.port), handler)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise CarfError(f"port {review.cfg.port} on 127.0.0.1 is in use (another `carf review`?)",
                            hint="pass --port N, or --port 0 for any free port") from None
        raise
    port = server.server_address[1]
    handler.allowed_hosts = {f"127.0.0.1:{port}", f"localhost:{port}"}
    return server
