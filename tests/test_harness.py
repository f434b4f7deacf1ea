"""The test tree's own safety nets (tests/conftest.py), each made to fire for real: a hard bound
that ends a run whose failed test then hangs in teardown, and a browser whose processes all end
with its test, even when closing it fails."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT, _alive, _pids_with_argument, _process_tree, launch_chromium

INNER_CONFTEST = """
import sys
sys.path.insert(0, {root!r})
from tests.conftest import (  # noqa: F401 - the hooks under test, registered by name
    pytest_exception_interact,
    pytest_runtest_protocol,
    pytest_sessionstart,
)
"""
FAILS_THEN_HANGS = """
import time
import pytest

@pytest.fixture
def hangs_in_teardown():
    yield
    time.sleep(600)

@pytest.mark.timeout(2)
def test_fails_then_hangs_in_teardown(hangs_in_teardown):
    assert False, "failed on purpose"
"""


def test_a_failed_test_that_hangs_in_teardown_still_ends_the_run_with_its_stacks(
    tmp_path: Path,
) -> None:
    # pytest's faulthandler plugin (and pytest-timeout) cancel their timers when a test fails, and
    # that once cancelled the hard bound too: this teardown would then sleep its 600 s.
    (tmp_path / "conftest.py").write_text(INNER_CONFTEST.format(root=str(ROOT)))
    (tmp_path / "test_inner.py").write_text(textwrap.dedent(FAILS_THEN_HANGS))
    stacks = tmp_path / "hang-stacks.txt"
    env = {**os.environ, "RISO_HANG_STACKS": str(stacks)}
    t0 = time.monotonic()
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider"]
    command += ["--rootdir", str(tmp_path), str(tmp_path / "test_inner.py")]
    done = subprocess.run(
        command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    elapsed_s = time.monotonic() - t0
    text = stacks.read_text()
    assert done.returncode != 0, done.stdout
    assert "test_fails_then_hangs_in_teardown ran past 4 s" in text, text
    # Every thread's stack, down to the teardown's sleep.
    assert "hangs_in_teardown" in text and "test_inner.py" in text, text
    assert elapsed_s < 100, f"the run took {elapsed_s:.0f} s: the bound did not end it"


@pytest.mark.browser
@pytest.mark.timeout(120)
def test_a_tests_chromium_ends_with_it_even_when_closing_it_fails(playwright_driver: Any) -> None:
    args = ["--headless=new", "--no-sandbox", "--disable-gpu"]
    tag = f"--riso-test-browser=harness-{os.getpid()}"
    with launch_chromium(playwright_driver, args, tag=tag) as browser:
        page = browser.new_page()
        page.set_content("<p>a renderer</p>")
        (root,) = _pids_with_argument(tag)
        tree = _process_tree(root)
        assert len(tree) >= 3, tree  # the browser, its zygote, a renderer at least

        def failing_close(*_: Any, **__: Any) -> None:
            raise RuntimeError("the driver lost the browser")

        browser.close = failing_close
    alive = [pid for pid, started in tree if _alive(pid, started)]
    assert alive == [], f"processes of the test's Chromium outlived it: {alive}"
