"""The optimizer in a real headless browser: the cost plot's series, the pace, a live rate change.

Shares the server / browser fixtures and helpers of ``tests/test_browser.py`` (a short synthetic
rig served in this process, Debian's chromium through Playwright). The plotted series are read
from the page itself: the uPlot chart object behind each ``.uplot`` DOM node (found through
React's hook state), so what is checked is what the browser draws, not what the server meant
to send.
"""
# The shared fixtures (app, browser, page) are imported by name and then requested as
# parameters, which ruff reads as redefinitions:
# ruff: noqa: F811

from __future__ import annotations

import math
import re
import time

import pytest
from test_browser import (  # noqa: F401  (fixtures are used by name)
    CHROMIUM_PATH,
    app,
    browser,
    button,
    chromium_available,
    page,
    wait_for,
)

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(),
                       reason=f"chromium not found at {CHROMIUM_PATH} (apt install chromium)"),
]

#: Page script: ``{chart title: {"labels", "data"}}`` of every uPlot chart on the page, each
#: series a list of numbers (null for NaN / missing). The uPlot instance is found in the hook
#: state (a ref) of the React components above the chart's DOM node: that object is the chart
#: itself, so ``data`` is what it currently draws (a fiber's props may be a stale render's).
READ_UPLOTS = """
() => {
  const isChart = v => v && Array.isArray(v.series) && Array.isArray(v.data) && v.root;
  const out = {};
  for (const el of document.querySelectorAll('.uplot')) {
    let host = el;  // uPlot builds .uplot itself: the React node is an ancestor
    while (host && !Object.keys(host).some(k => k.startsWith('__reactFiber'))) {
      host = host.parentElement;
    }
    if (!host) continue;
    const key = Object.keys(host).find(k => k.startsWith('__reactFiber'));
    let chart = null;
    for (let f = host[key], up = 0; f && up < 40 && !chart; f = f.return, up++) {
      for (let h = f.memoizedState, n = 0; h && n < 50 && !chart; h = h.next, n++) {
        const v = h.memoizedState;
        if (isChart(v)) chart = v;
        else if (v && isChart(v.current)) chart = v.current;
      }
    }
    if (!chart || chart.root !== el) continue;
    const title = el.querySelector('.u-title');
    out[title ? title.textContent : String(Object.keys(out).length)] = {
      labels: chart.series.map(s => s.label),
      data: chart.data.map(s => Array.from(s, v => (Number.isFinite(v) ? v : null))),
    };
  }
  return out;
}
"""


def cost_plot(page) -> dict:
    """The "Cost vs iteration" chart as the page holds it: ``{"labels", "data"}``."""
    page.get_by_role("tab", name="Cost").click()
    charts: dict = {}

    def found() -> bool:
        charts.update(page.evaluate(READ_UPLOTS))
        return "Cost vs iteration" in charts

    wait_for(found, 20, "the cost chart in the page")
    return charts["Cost vs iteration"]


def select_pace(page, label: str) -> None:
    page.get_by_label("Pace (it/s)", exact=True).click()
    page.get_by_role("option", name=label, exact=True).click()


def set_number(page, label: str, value: str) -> None:
    box = page.get_by_label(label, exact=True)
    box.fill(value)
    box.press("Enter")


def test_cost_plot_draws_total_motion_and_gravity(app, page):
    st = app.state
    button(page, "Reset").click()
    wait_for(lambda: st.snapshot.status == "idle" and not st.snapshot.history, 10, "reset")
    select_pace(page, "max")
    wait_for(lambda: st.pace is None, 10, "pace max")
    set_number(page, "Iterations", "60")
    wait_for(lambda: app.optimizer_panel.gui_iterations.value == 60, 10, "60 iterations")
    button(page, "Run").click()
    wait_for(lambda: st.snapshot.status == "done", 60, "the run")
    n = len(st.snapshot.history)
    chart = cost_plot(page)

    def drawn() -> bool:
        chart.update(cost_plot(page))
        return len(chart["data"][0]) == n

    wait_for(drawn, 20, "the whole run in the page's chart")
    labels, data = chart["labels"], chart["data"]
    assert labels[1:4] == ["total", "motion", "gravity"]
    for name, series in zip(labels[1:4], data[1:4], strict=True):
        assert len(series) == n and all(v is not None and v > 0 for v in series), name
    # the terms add up to the total, point by point (what is drawn is the core's records)
    for i in range(n):
        assert math.isclose(data[2][i] + data[3][i], data[1][i], rel_tol=1e-6)
    assert data[1][-1] < data[1][0]  # and the run lowered the cost


def test_rate_change_3_s_into_a_default_run_lands_inside_it(app, page):
    st = app.state
    button(page, "Reset").click()
    wait_for(lambda: st.snapshot.status == "idle" and not st.snapshot.history, 10, "reset")
    # the defaults: 200 iterations at 20 it/s, learning rate 0.01
    select_pace(page, "20")
    set_number(page, "Iterations", "200")
    set_number(page, "Learning rate", "0.01")
    panel = app.optimizer_panel
    wait_for(lambda: st.pace == 20 and panel.gui_iterations.value == 200
             and panel.gui_learning_rate.value == pytest.approx(0.01), 10, "the defaults")
    button(page, "Run").click()
    t_run = time.monotonic()
    wait_for(lambda: st.snapshot.status == "running", 20, "the run to start")
    page.get_by_text(re.compile(r"\d it/s")).first.wait_for(timeout=5_000)  # status: it/s
    time.sleep(max(0.0, 3.0 - (time.monotonic() - t_run)))
    set_number(page, "Learning rate", "0.02")
    wait_for(lambda: st.optimizer.learning_rate == pytest.approx(0.02), 10, "the new rate")
    assert st.snapshot.status == "running", "the run ended before the change"
    wait_for(lambda: st.snapshot.status == "done", 60, "the run to finish")
    took = time.monotonic() - t_run
    hist = st.snapshot.history
    changed_at = st.snapshot.learning_rate_changes[-1][0]
    assert hist[-1].iteration == 200 and 0 < changed_at < 200
    assert took >= 8.0, f"200 iterations at 20 it/s took only {took:.1f} s"
    assert all(r.learning_rate == pytest.approx(0.01) for r in hist[1:] if r.iteration
               <= changed_at)
    assert all(r.learning_rate == pytest.approx(0.02) for r in hist if r.iteration
               > changed_at)
    # the page's cost plot shows the step in its learning-rate series
    chart = cost_plot(page)

    def drawn() -> bool:
        chart.update(cost_plot(page))
        return len(chart["data"][0]) == len(hist)

    try:
        wait_for(drawn, 20, "the whole run in the page's chart")
    except AssertionError:
        raise AssertionError(f"page chart {[len(x) for x in chart['data']]}, "
                             f"{len(hist)} records, server {[len(x) for x in app.plots.cost.data]}"
                             ) from None
    it, rate = chart["data"][0], chart["data"][4]
    assert chart["labels"][4] == "learning rate"
    assert {round(v, 6) for v in rate[1:]} == {0.01, 0.02}
    first_new = min(i for i, v in zip(it, rate, strict=True) if v == pytest.approx(0.02))
    assert first_new == changed_at + 1
