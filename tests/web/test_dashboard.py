"""The experimenter dashboard in headless Chromium: a study from sign-in to its results."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import LiveServer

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
    page.locator("#run-token").filter(has_not_text="shown only").wait_for()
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
    assert page.locator("#downloads button").count() == 6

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

    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(artifacts_dir / "dashboard.png"))
    page.screenshot(path=str(artifacts_dir / "dashboard_full.png"), full_page=True)
