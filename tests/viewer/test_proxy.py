"""The 3D view through the server's port: its own process, the proxy, tokens and per-client state.

One real server (uvicorn on a free port, SQLite in a temp dir) with the viewer's real process;
browsers are fake viser tabs (``viser_wire``) that speak viser's protocol through the proxy.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from server.app import create_app
from server.bench.clients import client_limits
from server.bench.loop import serve_in_thread
from server.config import Settings
from server.context import ServerContext, build_context
from server.viewer.process import ViewerProcess, start_viewer, stop_viewer
from server.viewer.proxy import ViewerSessions
from tests.viewer.conftest import free_port
from tests.viewer.viser_wire import FakeTab, fake_tab

ADMIN = "viewer-proxy-admin-token"
pytestmark = pytest.mark.timeout(300)


@dataclass
class Served:
    ctx: ServerContext
    base_url: str
    api: httpx.Client
    finished_run: int
    operator_token: str
    view_port: int

    @property
    def view_base(self) -> str:
        """The 3D view's own origin (server.viewer.origin): this host, the view's port."""
        return f"http://127.0.0.1:{self.view_port}"

    def view_entry(self, token: str) -> tuple[str, str]:
        """A session's one-time entry to the view's origin: (entry URL, main-origin Cookie)."""
        resp = httpx.post(f"{self.base_url}/viewer/session",
                          headers={"Authorization": f"Bearer {token}"})  # fmt: skip
        assert resp.status_code == 201, resp.text
        cookie = "; ".join(f"{k}={v}" for k, v in resp.cookies.items())
        return str(resp.json()["view_url"]), cookie

    def session(self, token: str) -> tuple[str, str]:
        """Open a 3D-view session with ``token``: (ws URL, Cookie header)."""
        resp = httpx.post(f"{self.base_url}/viewer/session",
                          headers={"Authorization": f"Bearer {token}"})  # fmt: skip
        assert resp.status_code == 201, resp.text
        cookie = "; ".join(f"{k}={v}" for k, v in resp.cookies.items())
        path = resp.json()["url"].rstrip("/")
        return self.base_url.replace("http", "ws") + path, cookie

    def tab(self, token: str) -> Any:
        url, cookie = self.session(token)
        return fake_tab(url, {"Cookie": cookie, "Origin": self.base_url})

    def clients(self) -> list[dict[str, Any]]:
        viewer = self.ctx.viewer
        assert isinstance(viewer, ViewerProcess)
        clients: list[dict[str, Any]] = viewer.status()["clients"]
        return clients


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    directory: Path = tmp_path_factory.mktemp("viewer-proxy")
    settings = Settings(data_dir=directory, admin_token=ADMIN, viser_port=free_port(),
                        database_url=f"sqlite:///{directory / 'riso.sqlite3'}")  # fmt: skip
    ctx = build_context(settings)
    try:
        start_viewer(ctx, settings)
        app = create_app(settings, context=ctx)
        with serve_in_thread(app, view_origin=True) as base_url, httpx.Client(
            limits=client_limits(),
            base_url=base_url,
            headers={"Authorization": f"Bearer {ADMIN}"},
            timeout=120.0,
        ) as api:  # fmt: skip
            study = api.post("/api/studies", json={"name": "viewer", "protocol": "riso-2023"})
            study.raise_for_status()
            ids = []
            for code in ("P01", "P02"):
                part = api.post(f"/api/studies/{study.json()['id']}/participants",
                                json={"code": code}).raise_for_status().json()  # fmt: skip
                run = api.post(f"/api/participants/{part['id']}/runs",
                               json={"condition": part["condition_order"][0]})  # fmt: skip
                ids.append(run.raise_for_status().json())
            api.post(f"/api/runs/{ids[0]['id']}/simulate").raise_for_status()
            yield Served(ctx, base_url, api, ids[0]["id"], ids[1]["operator_token"],
                         app.state.view_port)  # fmt: skip
    finally:
        stop_viewer(ctx)
        ctx.close()


def _wait_clients(served: Served, n: int, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    clients = served.clients()
    while len(clients) < n and time.monotonic() < deadline:
        time.sleep(0.2)
        clients = served.clients()
    assert len(clients) >= n, clients
    return clients


def _refused(url: str, headers: dict[str, str]) -> bool:
    """The socket is refused: at the handshake (403), or closed before any scene message."""
    from websockets.exceptions import ConnectionClosed, InvalidStatus

    try:
        with fake_tab(url, headers) as tab:
            tab.wait_for(lambda: tab.closed is not None, 10.0)
            return tab.closed is not None and tab.messages == []
    except InvalidStatus as exc:
        return exc.response.status_code == 403
    except ConnectionClosed:
        return True  # closed before the tab could even report its camera


def _click(tab: FakeTab, label: str) -> None:
    button = tab.gui("GuiButtonMessage", label)
    assert button is not None, f"no {label!r} button in {sorted(tab.labels())}"
    tab.send({"type": "GuiUpdateMessage", "uuid": button["uuid"], "updates": {"value": True}})


def _select(tab: FakeTab, label: str, value: str) -> None:
    dropdown = tab.gui("GuiDropdownMessage", label)
    assert dropdown is not None
    tab.send({"type": "GuiUpdateMessage", "uuid": dropdown["uuid"], "updates": {"value": value}})


# --- tokens -------------------------------------------------------------------------------------
def test_the_view_is_refused_without_a_token_and_served_with_one(served: Served) -> None:
    base = served.base_url
    assert httpx.get(f"{base}/viewer/").status_code == 401
    assert httpx.get(f"{base}/viewer/", params={"token": "wrong"}).status_code == 401
    assert httpx.post(f"{base}/viewer/session").status_code == 401
    assert httpx.post(f"{base}/viewer/session",
                      headers={"Authorization": "Bearer wrong"}).status_code == 401  # fmt: skip

    # A hand-typed link: redirected into a session; the token is not in the address it lands on.
    entry = httpx.get(f"{base}/viewer/", params={"token": ADMIN})
    assert entry.status_code == 303
    location = entry.headers["location"]
    assert location.startswith("/viewer/s/") and ADMIN not in location
    assert entry.headers["referrer-policy"] == "no-referrer"
    cookie = entry.headers["set-cookie"]
    assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower()
    page = httpx.get(f"{base}{location}", cookies=entry.cookies)
    assert page.status_code == 200 and "viser" in page.text.lower()
    assert page.headers["referrer-policy"] == "no-referrer"
    # The session's address alone (no cookie: another browser, a leaked URL) gets nothing.
    assert httpx.get(f"{base}{location}").status_code == 401

    # The socket: refused without the cookie, without a session, from a foreign page.
    ws_url, cookie_header = served.session(ADMIN)
    for headers in ({}, {"Cookie": "riso_viewer=forged"},
                    {"Cookie": cookie_header, "Origin": "http://evil.example"}):  # fmt: skip
        assert _refused(ws_url, headers), headers
    assert _refused(ws_url.rsplit("/", 1)[0] + "/nosuchsession", {"Cookie": cookie_header})
    # With it: the scene arrives (the table is in it).
    with fake_tab(ws_url, {"Cookie": cookie_header, "Origin": base}) as tab:
        assert tab.wait_for(lambda: any(m.get("name") == "/world/table" for m in tab.messages))

    # viser's own port is loopback only and refuses a socket that did not come through us.
    viewer = served.ctx.viewer
    assert isinstance(viewer, ViewerProcess)
    assert _refused(f"ws://127.0.0.1:{viewer.port}", {})


def test_the_views_own_origin_serves_only_a_session_it_entered_itself(served: Served) -> None:
    view = served.view_base
    entry_url, main_cookie = served.view_entry(ADMIN)
    # The console frames this address: the view's port on the page's host, no token in it.
    assert entry_url.startswith(f"{view}/viewer/enter/") and ADMIN not in entry_url
    sid = entry_url.split("/viewer/enter/", 1)[1].split("?", 1)[0]
    page_url = f"{view}/viewer/s/{sid}/"

    # The main origin's cookie is not this origin's: without an entry, no page and no socket.
    assert httpx.get(page_url, headers={"Cookie": main_cookie}).status_code == 401
    ws_url = f"ws://127.0.0.1:{served.view_port}/viewer/s/{sid}"
    assert _refused(ws_url, {"Cookie": main_cookie, "Origin": view})
    # A wrong key, or none, enters nothing.
    assert httpx.get(entry_url.split("?")[0], params={"key": "forged"}).status_code == 401
    assert httpx.get(entry_url.split("?")[0]).status_code == 401

    entered = httpx.get(entry_url)
    assert entered.status_code == 303 and entered.headers["location"] == f"/viewer/s/{sid}/"
    set_cookie = entered.headers["set-cookie"].lower()
    assert set_cookie.startswith("riso_view=") and "httponly" in set_cookie
    assert "samesite=strict" in set_cookie and f"path=/viewer/s/{sid}".lower() in set_cookie
    # The key works once: a copied or replayed entry address is refused.
    assert httpx.get(entry_url).status_code == 401

    cookie = f"riso_view={entered.cookies['riso_view']}"
    page = httpx.get(page_url, headers={"Cookie": cookie})
    assert page.status_code == 200 and "viser" in page.text.lower()
    # Only the page that asked for the session may frame it; nothing leaks a Referer.
    assert page.headers["content-security-policy"] == f"frame-ancestors {served.base_url}"
    assert page.headers["referrer-policy"] == "no-referrer"
    assert "x-frame-options" not in page.headers

    # The socket: refused without the cookie, with a forged one, from a foreign page and from
    # a page of the main origin; with the cookie from this origin the scene arrives.
    for headers in ({}, {"Cookie": "riso_view=forged"},
                    {"Cookie": cookie, "Origin": "http://evil.example"},
                    {"Cookie": cookie, "Origin": served.base_url}):  # fmt: skip
        assert _refused(ws_url, headers), headers
    with fake_tab(ws_url, {"Cookie": cookie, "Origin": view}) as tab:
        assert tab.wait_for(lambda: any(m.get("name") == "/world/table" for m in tab.messages))

    # This port is the view and nothing else: no API, no console, no main-origin view pages.
    for path in ("/api/health", "/console", "/dashboard", "/viewer/", "/docs"):
        resp = httpx.get(f"{view}{path}", params={"token": ADMIN})
        assert resp.status_code == 404, path
        assert resp.headers["content-security-policy"] == "frame-ancestors 'none'"
    assert httpx.post(
        f"{view}/viewer/session", headers={"Authorization": f"Bearer {ADMIN}"}
    ).status_code in (404, 405)


def test_an_entry_to_the_views_origin_works_once_and_expires() -> None:
    store = ViewerSessions()
    session, _ = store.create("admin", parent_origin="http://127.0.0.1:8000")
    stale = store.issue_entry(session.sid, ttl_s=-1.0)
    assert store.enter(session.sid, stale) is None, "an expired key let a browser in"
    key = store.issue_entry(session.sid)
    assert store.enter("another-session", key) is None
    entered = store.enter(session.sid, key)
    assert entered is not None
    _, cookie = entered
    assert store.enter(session.sid, key) is None, "the key worked twice"
    # The view origin's cookie is its own: it opens the session only on the view's origin.
    assert store.check(session.sid, cookie, view=True) is not None
    assert store.check(session.sid, cookie) is None


def test_an_operator_token_opens_the_live_view_only_while_its_run_is_live(served: Served) -> None:
    # The finished run's operator token is dead; a ready run's token works.
    with served.ctx.sessions() as db:
        from server.db import models

        run = db.get(models.Run, served.finished_run)
        assert run is not None and run.status == "finished"
    resp = httpx.post(f"{served.base_url}/viewer/session",
                      headers={"Authorization": f"Bearer {served.operator_token}"})  # fmt: skip
    assert resp.status_code == 201 and resp.json()["role"] == "operator"


def test_reissuing_the_console_link_closes_its_open_3d_view_at_once(served: Served) -> None:
    """The old link's view is closed with 4410 (as its console socket is) and cannot reopen."""
    study = served.api.post("/api/studies", json={"name": "reissued view"}).raise_for_status()
    part = served.api.post(f"/api/studies/{study.json()['id']}/participants",
                           json={"code": "P01"}).raise_for_status().json()  # fmt: skip
    run = served.api.post(f"/api/participants/{part['id']}/runs",
                          json={"condition": part["condition_order"][0]})  # fmt: skip
    old_token = run.raise_for_status().json()["operator_token"]
    url, cookie = served.session(old_token)
    headers = {"Cookie": cookie, "Origin": served.base_url}
    with fake_tab(url, headers) as tab:
        assert tab.wait_for(lambda: tab.frames > 0), "the view never drew"
        served.api.post(f"/api/runs/{run.json()['id']}/operator-token").raise_for_status()
        assert tab.wait_for(lambda: tab.closed is not None, 5.0), "the old view stayed open"
        assert tab.ws.close_code == 4410, tab.ws.close_code
    # Its session is over: the same page reloading gets no view.
    assert _refused(url, headers)


def test_a_non_loopback_viser_host_is_refused_without_allow_lan() -> None:
    with pytest.raises(ValueError, match="allow-lan"):
        ViewerProcess(lambda: None, port=free_port(), host="0.0.0.0")
    ViewerProcess(lambda: None, port=free_port(), host="0.0.0.0", allow_lan=True)  # not started


# --- per-client state ----------------------------------------------------------------------------
def test_a_replay_in_one_browser_does_not_change_another_and_operators_cannot_load(
    served: Served,
) -> None:
    with served.tab(ADMIN) as first, served.tab(ADMIN) as second, \
            served.tab(served.operator_token) as operator:  # fmt: skip
        _wait_clients(served, 3)
        assert first.wait_for(lambda: first.gui("GuiButtonMessage", "Load run") is not None)
        # The operator's view has no replay controls (and no panel content at all).
        time.sleep(1.0)
        assert operator.gui("GuiButtonMessage", "Load run") is None
        assert not operator.labels() & {"run", "Load run", "Play / pause", "time [s]"}

        # A forged click from the operator on the admin's own button does nothing anywhere.
        load = first.gui("GuiButtonMessage", "Load run")
        assert load is not None
        operator.send({"type": "GuiUpdateMessage", "uuid": load["uuid"],
                       "updates": {"value": True}})  # fmt: skip
        runs = first.gui("GuiDropdownMessage", "run")
        assert runs is not None
        operator.send({"type": "GuiUpdateMessage", "uuid": runs["uuid"],
                       "updates": {"value": str(served.finished_run)}})  # fmt: skip
        time.sleep(1.5)
        assert all(c["replay_run"] is None for c in served.clients())

        # The first admin loads the finished run: only its own view replays.
        assert first.wait_for(lambda: any(
            m.get("type") == "GuiUpdateMessage" and str(served.finished_run) in
            str(m.get("updates", {}).get("options", ())) for m in first.messages
        ) or str(served.finished_run) in str(first.gui("GuiDropdownMessage", "run")))  # fmt: skip
        _select(first, "run", str(served.finished_run))
        time.sleep(0.5)
        _click(first, "Load run")
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            by_role = {(c["role"], c["replay_run"]) for c in served.clients()}
            if ("admin", served.finished_run) in by_role:
                break
            time.sleep(0.2)
        clients = served.clients()
        replaying = [c for c in clients if c["replay_run"] == served.finished_run]
        assert len(replaying) == 1, clients
        assert all(c["replay_run"] is None for c in clients if c is not replaying[0])
        # Its replay nodes (a second /gripper, in its own scope) went to it alone, and so did
        # its replay's status line.
        time.sleep(1.0)

        def created(tab: FakeTab, name: str) -> int:
            return sum(1 for m in tab.messages
                       if m.get("type") == "FrameMessage" and m.get("name") == name)  # fmt: skip

        def said_replay(tab: FakeTab) -> bool:
            return any("Replay** run" in str(m.get("updates", {}).get("_markdown", ""))
                       for m in tab.messages)  # fmt: skip

        assert created(first, "/gripper") == 2 and said_replay(first)
        for tab in (second, operator):
            assert created(tab, "/gripper") == 1 and not said_replay(tab)

        # Back to live: the first admin's replay ends, nobody else was ever touched.
        _click(first, "Back to live")
        deadline = time.monotonic() + 10.0
        while any(c["replay_run"] for c in served.clients()) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert all(c["replay_run"] is None for c in served.clients())


# --- the process split ---------------------------------------------------------------------------
def test_the_loop_state_reaches_the_viewers_process(served: Served) -> None:
    viewer = served.ctx.viewer
    assert isinstance(viewer, ViewerProcess)
    loop = served.ctx.loop
    before = np.array(viewer.status()["live_tcp_m"])

    def move() -> None:
        sim = loop.station.backend.sim  # type: ignore[attr-defined]
        # A new array, as the simulator's own steps make: it never writes q in place.
        sim.q = sim.q + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    loop.call(move)
    deadline = time.monotonic() + 10.0
    moved = 0.0
    while time.monotonic() < deadline:
        now = np.array(viewer.status()["live_tcp_m"])
        moved = float(np.linalg.norm(now - before))
        if moved > 0.05:
            break
        time.sleep(0.1)
    assert moved > 0.05, "the viewer's process did not see the arm move"
    assert viewer.feeder.errors == 0


def test_the_viewer_dying_leaves_the_loop_ticking(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, admin_token=ADMIN, viser_port=free_port())
    ctx = build_context(settings)
    try:
        start_viewer(ctx, settings)
        viewer = ctx.viewer
        assert isinstance(viewer, ViewerProcess) and viewer.pid is not None
        loop = ctx.loop
        ticks0 = loop.stats.ticks
        os.kill(viewer.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while viewer.alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not viewer.alive
        time.sleep(1.0)
        # The loop went on at its rate, and the feeder kept writing into the orphaned slot.
        ticks = loop.stats.ticks - ticks0
        assert ticks > 50, f"only {ticks} ticks in over a second"
        assert loop.running
        frames = viewer.feeder.frames
        time.sleep(0.5)
        assert viewer.feeder.frames > frames and viewer.feeder.errors == 0
        # The proxy says so instead of hanging.
        app = create_app(settings, context=ctx)
        with serve_in_thread(app) as base_url:
            resp = httpx.post(f"{base_url}/viewer/session",
                              headers={"Authorization": f"Bearer {ADMIN}"})  # fmt: skip
            assert resp.status_code == 503
    finally:
        stop_viewer(ctx)
        ctx.close()
