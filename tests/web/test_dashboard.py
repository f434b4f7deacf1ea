"""The experimenter dashboard in headless Chromium: a study from sign-in to its results."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import LiveServer, open_run

pytestmark = pytest.mark.browser


def _simulate(page: Any) -> None:
    page.get_by_role("button", name="Simulate run").click()
    page.locator("#sim-progress").wait_for(state="visible")
    page.locator("#run-status").filter(has_text="finished").wait_for(timeout=120_000)


def test_dashboard_runs_a_simulated_study_and_shows_results(
    page: Any, live_server: LiveServer, artifacts_dir: Path
) -> None:
    page.goto(f"{live_server.base_url}/dashboard")
    page.get_by_label("Admin token").fill(live_server.admin_token)
    page.get_by_role("button", name="Sign in").click()

    page.get_by_label("Name").fill("Dashboard study")
    page.get_by_role("button", name="Create study").click()
    page.locator("#study-title").filter(has_text="Dashboard study").wait_for()

    for code in ("P01", "P02"):
        page.get_by_label("Participant code").fill(code)
        page.get_by_role("button", name="Add participant").click()
        page.locator(f'#roster tr[data-code="{code}"]').wait_for()
    orders = page.locator("#roster tbody td.order").all_text_contents()
    # Counterbalanced: one participant starts with each condition.
    assert sorted(o.split(" → ")[0] for o in orders) == ["Human", "Shared"]

    p01 = page.locator('#roster tr[data-code="P01"]')
    p01.get_by_role("button", name="run").click()
    page.locator("#run-console").filter(has_text="Open console").wait_for()
    assert page.locator("#run-console").get_attribute("href").startswith("/console?token=")
    # The setup sheet lists every object of the protocol with its coordinates.
    rows = page.locator("#sheet tbody tr")
    assert rows.count() == 15

    _simulate(page)
    # One row per attempt: usually one per object, but a retried pile or a given-up attempt
    # changes the count, so the page must show exactly the trials the server recorded.
    study_id = live_server.api.get("/api/studies").json()[-1]["id"]
    roster = live_server.api.get(f"/api/studies/{study_id}/participants").json()
    run_id = next(p for p in roster if p["code"] == "P01")["runs"][-1]
    trials = live_server.api.get(f"/api/runs/{run_id}").json()["trials"]
    assert len(trials) >= 10
    assert page.locator("#trials tbody tr").count() == len(trials)

    # The paired analysis needs both of P01's runs: create and simulate the second one too.
    p01.get_by_role("button", name="run").click()
    page.locator("#run-status").filter(has_text="ready").wait_for()
    _simulate(page)
    page.locator("#results-info").filter(has_text="1 participant").wait_for(timeout=30_000)

    assert page.locator("#per-object tbody tr").count() == 15
    assert "%" in page.locator("#per-object tbody").text_content()
    success_row = page.locator('#metrics tr[data-metric="success"]')
    cells = success_row.locator("td").all_text_contents()
    # Both conditions show a mean (the SE needs a second participant).
    assert all(c[0].isdigit() for c in cells[1:3]), cells
    page.wait_for_function(
        "document.getElementById('fig-metrics').naturalWidth > 0"
        " && document.getElementById('fig-per-object').naturalWidth > 0"
    )
    assert page.locator("#downloads button").count() == 9

    # An override is kept beside the automatic outcome.
    first = page.locator("#trials tbody tr").first
    first.get_by_role("button", name="Override…").click()
    page.get_by_label("Outcome").select_option("false")
    page.get_by_label("Failure reason").fill("knocked over")
    page.get_by_label("Note").fill("coded by test")
    page.get_by_role("button", name="Save").click()
    page.locator("#trials tbody tr").first.filter(has_text="coded by test").wait_for()

    with page.expect_download() as download_info:
        page.get_by_role("button", name="Trials · CSV").click()
    csv_path = download_info.value.path()
    header = Path(csv_path).read_text(encoding="utf-8").splitlines()[0]
    assert "trial_id" in header and "failure_reason" in header

    # P02 finishes one condition only: marked partial, left out of the tests, with the reason.
    p02 = page.locator('#roster tr[data-code="P02"]')
    p02.get_by_role("button", name="run").click()
    page.locator("#run-status").filter(has_text="ready").wait_for()
    _simulate(page)
    page.get_by_role("button", name="Refresh").click()
    page.locator("#results-info").filter(has_text="1 partial").wait_for(timeout=30_000)
    partial = page.locator('#results-partial li[data-participant="P02"]')
    assert "paired test needs both" in (partial.text_content() or "")
    # Normality, the rank test and power are on the page, and the sign of t and d_z is named.
    header = page.locator("#metrics thead").text_content() or ""
    assert "Shapiro" in header and "Wilcoxon" in header and "80 %" in header
    assert "−" in header, header
    assert "positive value means" in (page.locator("#sign-note").text_content() or "")
    # Nothing overflows the 1280 px page (the wide table scrolls inside its own box).
    assert page.evaluate("document.documentElement.scrollWidth") <= 1280
    page.locator("#fig-metrics").evaluate("img => img.decode()")
    page.locator("#results-panel").screenshot(path=str(artifacts_dir / "dashboard_results.png"))

    # A ready run whose link this browser never saw gets a fresh one from the dashboard.
    p02.get_by_role("button", name="run").click()
    page.locator("#run-status").filter(has_text="ready").wait_for()
    page.evaluate("sessionStorage.removeItem('riso.operatorTokens')")
    p02.locator("button.chip.ready").click()
    page.locator("#run-token").filter(has_text="New console link").wait_for()
    assert "New console link" in (page.locator("#run-token").text_content() or "")
    page.once("dialog", lambda d: d.accept())
    page.get_by_role("button", name="New console link").click()
    page.locator("#run-console").filter(has_text="Open console").wait_for()
    assert page.locator("#run-console").get_attribute("href").startswith("/console?token=")

    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(artifacts_dir / "dashboard.png"))
    page.screenshot(path=str(artifacts_dir / "dashboard_full.png"), full_page=True)


def test_the_dashboard_says_when_the_3d_view_is_not_running(
    page: Any, live_server: LiveServer
) -> None:
    # This test server runs no viewer process: the panel says so and frames nothing.
    page.goto(f"{live_server.base_url}/dashboard")
    page.get_by_label("Admin token").fill(live_server.admin_token)
    page.get_by_role("button", name="Sign in").click()
    page.get_by_role("button", name="Show 3D view").click()
    page.locator("#view-status").filter(has_text="3D view unavailable").wait_for()
    assert "not running" in (page.locator("#view-status").text_content() or "")
    assert page.locator("#dash-view").is_hidden()
    assert page.locator("#dash-viewer").get_attribute("src") is None
    # The dashboard is origin-keyed, so a view it frames renders in another process.
    response = page.request.get(f"{live_server.base_url}/dashboard")
    assert response.headers["origin-agent-cluster"] == "?1"


def test_a_run_simulating_in_another_tab_cannot_be_ended_from_the_dashboard(
    page: Any, live_server: LiveServer
) -> None:
    # Another tab (here: a REST client) simulates the run; this dashboard opens it meanwhile,
    # as after a reload. The server refuses to end it (409), so the page must not offer it.
    name = f"Simulating study {uuid.uuid4().hex[:8]}"
    run = live_server.new_run(name=name)
    outcome: dict[str, Any] = {}
    worker = threading.Thread(
        target=lambda: outcome.update(r=live_server.api.post(f"/api/runs/{run['id']}/simulate"))
    )
    worker.start()
    try:
        deadline = time.monotonic() + 60.0
        while live_server.api.get(f"/api/runs/{run['id']}").json()["status"] != "running":
            assert worker.is_alive() and time.monotonic() < deadline, outcome
            time.sleep(0.05)
        state_requests: list[str] = []
        page.on(
            "request",
            lambda r: (
                state_requests.append(r.url)
                if r.url.endswith(f"/api/runs/{run['id']}/state")
                else None
            ),
        )
        open_run(page, live_server, name, run["id"])
        page.locator("#run-status").filter(has_text="running").wait_for()
        page.locator("#live-robot").filter(has_text="not loaded").wait_for()
        # The station's name as it was set, not re-cased by the condition's style.
        assert f"station {run['station']}" in page.locator("#run-condition").inner_text()
        # Read while the simulation still runs (a whole run takes many seconds).
        state = page.evaluate(
            """() => ({finish: document.getElementById('run-finish').disabled,
                      abort: document.getElementById('run-abort').disabled,
                      trialTime: document.getElementById('live-trial-time').textContent})"""
        )
        assert worker.is_alive()
        assert state["finish"] and state["abort"], state
        # The trials run on the simulator's clock: no wall-clock difference is shown for them.
        assert state["trialTime"] == "—", state
        # Not on the robot: its live state is not asked for (each ask would be refused, 409).
        assert state_requests == []
    finally:
        worker.join(timeout=180.0)
    assert outcome["r"].status_code == 200, outcome["r"].text
    page.locator("#run-status").filter(has_text="finished").wait_for(timeout=30_000)


def test_a_reload_comes_back_to_the_open_run_and_the_roster_offers_no_second_run(
    page: Any, live_server: LiveServer
) -> None:
    name = f"Reload study {uuid.uuid4().hex[:8]}"
    run = live_server.new_run(name=name)
    failed: list[str] = []
    page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    open_run(page, live_server, name, run["id"])
    page.locator("#run-title").filter(has_text=f"Run #{run['id']}").wait_for()
    # Nothing the page asks for on the way is refused or missing.
    assert failed == []
    # The participant's run is ready: the roster says so instead of offering the next one,
    # which the server would refuse (409).
    row = page.locator("#roster tbody tr").filter(has_text=run["participant"])
    assert row.get_by_role("button", name="run").count() == 0
    assert f"run #{run['id']} is ready" in (row.locator("td").last.text_content() or "")
    page.reload()
    # Signed in from this tab's session: the same study and the same run panel, unasked.
    page.locator("#study-title").filter(has_text=name).wait_for()
    page.locator("#run-title").filter(has_text=f"Run #{run['id']}").wait_for()
    assert page.locator("#run-panel").is_visible()
    assert page.locator("#run-status").text_content() == "ready"
    # An address naming a run that does not exist opens the study and says so.
    study_id = page.evaluate("new URLSearchParams(location.hash.slice(1)).get('study')")
    page.evaluate(f"location.hash = 'study={study_id}&run=999999'")
    page.reload()
    page.locator("#message").filter(has_text="Run #999999").wait_for()
    page.locator("#study-title").filter(has_text=name).wait_for()
    assert not page.locator("#run-panel").is_visible()
