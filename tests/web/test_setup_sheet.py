"""The setup sheet: a 2D grid labelled in x and y, no label clipped or on another, one A4 page."""

from __future__ import annotations

import re
import uuid
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import LiveServer, open_run

pytestmark = pytest.mark.browser

# Every label's box, and whether any two overlap or one leaves the drawing.
LABEL_CHECK = """() => {
  const svg = document.querySelector('#sheet svg');
  const vb = svg.viewBox.baseVal;
  // Screen boxes (they include rotations), in the drawing's own units.
  const r = svg.getBoundingClientRect();
  const k = vb.width / r.width;
  const boxes = [...svg.querySelectorAll('text.l, text.ax')].map((t) => {
    const b = t.getBoundingClientRect();
    return {text: t.textContent, x: (b.x - r.x) * k, y: (b.y - r.y) * k, w: b.width * k,
            h: b.height * k};
  });
  const clipped = boxes.filter(
    (b) => b.x < 0 || b.y < 0 || b.x + b.w > vb.width || b.y + b.h > vb.height);
  const overlaps = [];
  for (let i = 0; i < boxes.length; i++) for (let j = i + 1; j < boxes.length; j++) {
    const a = boxes[i], b = boxes[j];
    const hit = a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
    if (hit) overlaps.push([a.text, b.text]);
  }
  const xs = [...svg.querySelectorAll('text.l[text-anchor="end"]')].map((t) => t.textContent);
  const ys = [...svg.querySelectorAll('text.l[text-anchor="middle"]')].map((t) => t.textContent);
  return {clipped: clipped.map((b) => b.text), overlaps, xs, ys};
}"""


def _open_run_sheet(page: Any, live_server: LiveServer) -> None:
    # A study name of its own: every test of the session shares one server.
    name = f"Setup sheet study {uuid.uuid4().hex[:8]}"
    run = live_server.new_run(name=name)
    open_run(page, live_server, name, run["id"])
    page.locator("#run-panel").wait_for()
    page.locator("#sheet svg").wait_for(state="attached")
    # The sheet sits in a collapsed <details> on the run panel: open it to measure its labels.
    page.evaluate("document.getElementById('sheet').closest('details').open = true")
    page.locator("#sheet svg").wait_for()


def test_the_sheet_has_a_labelled_2d_grid_with_nothing_clipped_or_overlapping(
    page: Any, live_server: LiveServer, artifacts_dir: Path
) -> None:
    _open_run_sheet(page, live_server)
    page.locator("#sheet").screenshot(path=str(artifacts_dir / "setup_sheet.png"))
    check = page.evaluate(LABEL_CHECK)
    assert check["clipped"] == [], check["clipped"]
    assert check["overlaps"] == [], check["overlaps"]
    # Grid labels every 10 cm along both axes, covering the table (x 0.2-0.8, y -0.4-0.4).
    assert {"0.2", "0.5", "0.8"} <= set(check["xs"]), check["xs"]
    assert {"-0.4", "0.0", "0.4"} <= set(check["ys"]), check["ys"]


def test_the_sheet_prints_on_exactly_one_a4_page(
    page: Any, live_server: LiveServer, artifacts_dir: Path
) -> None:
    _open_run_sheet(page, live_server)
    # What the Print button does, without the print dialog: the sheet alone, in print media.
    page.evaluate(
        """() => {
        const root = document.getElementById('print-root');
        root.innerHTML = '<h1>Setup sheet</h1>' + document.getElementById('sheet').innerHTML;
        document.body.classList.add('print-sheet');
    }"""
    )
    pdf = page.pdf(format="A4", prefer_css_page_size=True)
    (artifacts_dir / "setup_sheet.pdf").write_bytes(pdf)
    pages = len(re.findall(rb"/Type\s*/Page(?!s)", pdf))
    assert pages == 1, f"the setup sheet printed on {pages} pages"


def test_the_sheet_draws_the_stations_scene_not_a_copy(page: Any, live_server: LiveServer) -> None:
    """A station whose table is deeper (x to 0.95 m) and whose bin is on the other side gets a
    sheet drawn to that scene: the page has no table or bin of its own."""
    scene = live_server.api.get("/api/scene").json()
    scene["table"]["x_max_m"] = 0.95
    scene["bin"] = {"x_min_m": 0.30, "x_max_m": 0.54, "y_min_m": 0.42, "y_max_m": 0.60}
    page.route(
        f"{live_server.base_url}/api/scene",
        lambda route: route.fulfill(status=200, content_type="application/json", json=scene),
    )
    _open_run_sheet(page, live_server)
    check = page.evaluate(LABEL_CHECK)
    assert "0.9" in check["xs"], check["xs"]
    assert "0.6" in check["ys"], check["ys"]
    bin_label_y = page.evaluate(
        """() => {
        const label = [...document.querySelectorAll('#sheet svg text.ax')]
          .find((t) => t.textContent === 'bin');
        const table = document.querySelector('#sheet svg rect.t').getBoundingClientRect();
        const b = label.getBoundingClientRect();
        return {bin_x: b.x + b.width / 2, table_x: table.x + table.width / 2};
    }"""
    )
    # y to the robot's left is drawn to the left: a bin at positive y is left of the table.
    assert bin_label_y["bin_x"] < bin_label_y["table_x"], bin_label_y
