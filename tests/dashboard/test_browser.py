"""The dashboard in headless Chromium against a real ``modnn serve`` with a trained champion.

Checks that each page loads, that its plotly charts render with data (traces with points),
that a promotion made through the page's dialog, with its reason, lands in the audit log,
and saves a screenshot of every page (laptop and phone widths) under out/screenshots/.

Waits use CSS selectors, not JavaScript predicates: the page's Content-Security-Policy
forbids eval, which playwright's string predicates need.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.dashboard.conftest import LiveService

LAPTOP = {"width": 1366, "height": 900}
PHONE = {"width": 390, "height": 844}
PAGE_TIMEOUT_MS = 120_000  # the first model view rebuilds the model on a shared 2-core machine


def chart_points(page: Any, chart_id: str) -> list[int]:
    """Return the number of points of each plotly trace of a chart (x values, or z rows of a heatmap)."""
    return page.evaluate(  # type: ignore[no-any-return]
        """(id) => {
            const div = document.getElementById(id);
            if (!div || !div.data) return [];
            return div.data.map((t) => (t.x && t.x.length) || (t.z && t.z.length) || 0);
        }""",
        chart_id,
    )


def wait_page(page: Any, name: str) -> None:
    """Wait until the app says it finished rendering page ``name``; fail on its error page."""
    page.wait_for_selector(
        f"body[data-page={name}], body[data-page=error]", state="attached", timeout=PAGE_TIMEOUT_MS
    )
    if page.get_attribute("body", "data-page") == "error":
        raise AssertionError(f"the {name} page failed: {page.text_content('#page-error')}")


def goto(page: Any, fragment: str, name: str) -> None:
    """Navigate the app to ``fragment`` and wait for page ``name`` (the old page's marker is cleared first)."""
    page.evaluate("(f) => { document.body.dataset.page = 'navigating'; location.hash = f; }", fragment)
    wait_page(page, name)


@pytest.fixture
def open_page(browser: Any, live_service: LiveService) -> Iterator[Any]:
    """Return ``open(viewport)``: a signed-in page of a fresh browser context (no shared sessionStorage)."""
    contexts: list[Any] = []
    errors: list[str] = []

    def open_(viewport: dict[str, int] = LAPTOP) -> Any:
        context = browser.new_context(viewport=viewport)
        contexts.append(context)
        page = context.new_page()
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on(
            "requestfailed",
            lambda req: errors.append(f"request failed: {req.url}") if "127.0.0.1" not in req.url else None,
        )
        page.goto(live_service.url("/dashboard"))
        page.fill("#token", live_service.admin_token)
        page.click("#login-form button[type=submit]")
        wait_page(page, "buildings")
        return page

    yield open_
    for context in contexts:
        context.close()
    assert not errors, f"errors in the page: {errors}"


def test_sign_in_keeps_the_token_out_of_the_url(
    open_page, live_service: LiveService, screenshots: Path
) -> None:  # type: ignore[no-untyped-def]
    page = open_page()
    assert live_service.admin_token not in page.url
    assert page.evaluate("sessionStorage.getItem('modnn.adminToken')") == live_service.admin_token
    row = page.locator(f"tr[data-building='{live_service.building_id}']")
    assert live_service.building_name in row.inner_text()
    assert f"v{live_service.champion_version}" in row.inner_text()
    policy, fallback = (int(row.locator(f"td.source-{s}").inner_text()) for s in ("policy", "fallback"))
    assert policy > 0 and fallback >= 1  # the fixture's day of decisions, and its one fallback
    page.set_viewport_size({"width": LAPTOP["width"], "height": 300})  # the list is short
    page.screenshot(path=str(screenshots / "buildings.png"), full_page=True)
    page.set_viewport_size(LAPTOP)
    # A wrong token is refused and sends the user back to the sign-in form.
    page.evaluate("sessionStorage.setItem('modnn.adminToken', 'wrong-token')")
    page.reload()
    page.wait_for_selector("#login:not([hidden])")
    assert "refused" in page.text_content("#login-error")


def test_building_page_charts_models_and_audit(
    open_page, live_service: LiveService, screenshots: Path
) -> None:  # type: ignore[no-untyped-def]
    page = open_page()
    page.click(f"tr[data-building='{live_service.building_id}'] a")
    wait_page(page, "building")
    for chart in ("chart-temp", "chart-airflow", "chart-power", "chart-outdoor"):
        points = chart_points(page, chart)
        assert points and all(n > 0 for n in points), f"{chart}: {points}"
    # The decided airflow / power come from the stored decisions (a day of them).
    assert chart_points(page, "chart-airflow")[1] > 0
    # Every model version is listed with its gate checks colour-coded.
    rows = page.locator("#models tbody tr")
    assert rows.count() == len(live_service.versions)
    champion_row = page.locator(f"#models tr[data-version='{live_service.champion_version}']")
    assert "champion" in champion_row.inner_text()
    assert champion_row.locator(".chip.pass").count() >= 3  # TRV+, TRV-, MMD, MAE ...
    assert page.locator("#audit tbody tr").count() >= 1  # the automatic first promotion
    page.screenshot(path=str(screenshots / "building.png"), full_page=True)

    phone = open_page(PHONE)
    goto(phone, f"#/buildings/{live_service.building_id}", "building")
    assert all(n > 0 for n in chart_points(phone, "chart-temp"))
    width = phone.evaluate("document.documentElement.scrollWidth")
    assert width <= PHONE["width"], f"the page scrolls sideways on a phone ({width} px)"
    phone.screenshot(path=str(screenshots / "building-phone.png"), full_page=True)


def test_model_page_renders_every_chart(open_page, live_service: LiveService, screenshots: Path) -> None:  # type: ignore[no-untyped-def]
    page = open_page()
    goto(page, f"#/buildings/{live_service.building_id}/models/{live_service.champion_version}", "model")
    trajectories = chart_points(page, "chart-trajectories")
    assert len(trajectories) == 8 and all(
        n > 0 for n in trajectories
    )  # history, measured, 3 predictions, 3 u
    jacobian = page.evaluate("document.getElementById('chart-jacobian').data[0].z")
    assert len(jacobian) == 96 and all(len(row) == 96 for row in jacobian)
    mmd = chart_points(page, "chart-mmd")
    assert len(mmd) == 2 and all(n > 10 for n in mmd)
    assert all(n == 96 for n in chart_points(page, "chart-predictions"))
    curves = chart_points(page, "chart-training")
    assert len(curves) == 2 and all(n >= 1 for n in curves)
    assert page.locator("#gate tr.check-pass").count() >= 3
    for name in ("jacobian_min", "trv_probe_ch"):  # the checks beyond the recorded data are listed too
        assert page.locator(f"#gate tr[data-check='{name}'].check-pass").count() == 1
    page.screenshot(path=str(screenshots / "model.png"), full_page=True)

    # Another window: the view follows the window index in the fragment.
    page.fill("#window-input", "0")
    page.click("#window-show")
    page.wait_for_selector("#window-input[value='0']", state="attached", timeout=PAGE_TIMEOUT_MS)
    wait_page(page, "model")
    assert "window=0" in page.url
    assert all(n > 0 for n in chart_points(page, "chart-trajectories"))

    phone = open_page(PHONE)
    goto(phone, f"#/buildings/{live_service.building_id}/models/{live_service.champion_version}", "model")
    phone.screenshot(path=str(screenshots / "model-phone.png"), full_page=True)


def test_promote_with_a_reason_appears_in_the_audit_log(
    open_page, live_service: LiveService, screenshots: Path
) -> None:  # type: ignore[no-untyped-def]
    others = [m for m in live_service.versions if m["status"] != "champion"]
    assert others, "the run trained only the champion; the promotion test needs a second version"
    target = others[0]
    page = open_page()
    goto(page, f"#/buildings/{live_service.building_id}", "building")
    page.click(f"#models button.promote[data-version='{target['version']}']")
    page.wait_for_selector("#reason-dialog[open]")
    reason = f"dashboard test: promote v{target['version']} by hand"
    page.fill("#reason-input", reason)
    if not target["gate"]["passed"] or not target["has_policy"]:
        page.check("#force-input")
    page.screenshot(path=str(screenshots / "promote-dialog.png"))
    page.click("#reason-ok")
    page.wait_for_selector("#reason-dialog:not([open])", state="attached")
    wait_page(page, "building")
    page.wait_for_selector(f"#audit td.reason:has-text('{reason}')")
    assert f"v{target['version']}" in page.locator("#audit tbody tr").last.inner_text()
    champion_row = page.locator(f"#models tr[data-version='{target['version']}']")
    assert "champion" in champion_row.inner_text()

    # Roll back through the page too, so the other tests' champion is the trained one again.
    page.click("#rollback")
    page.wait_for_selector("#reason-dialog[open]")
    page.fill("#reason-input", "dashboard test: back to the trained champion")
    page.click("#reason-ok")
    page.wait_for_selector("#reason-dialog:not([open])", state="attached")
    wait_page(page, "building")
    page.wait_for_selector("#audit td.reason:has-text('back to the trained champion')")
    models = httpx.get(
        live_service.url(f"/v1/buildings/{live_service.building_id}/models"), headers=live_service.headers
    )
    assert models.json()["champion_version"] == live_service.champion_version
    page.screenshot(path=str(screenshots / "building-after-promote.png"), full_page=True)


def test_a_pruned_version_shows_its_record_without_promote_or_model_charts(
    open_page, live_service: LiveService
) -> None:  # type: ignore[no-untyped-def]
    """A version whose artifacts retention emptied: marked in the list without a Promote button; its
    page says why and shows the stored training curves, not the charts that need the model."""
    from sqlalchemy import delete, select
    from sqlalchemy.orm import undefer

    from service.storage.db import make_engine, make_sessionmaker
    from service.storage.models import ModelVersion

    engine = make_engine(live_service.database_url)
    sm = make_sessionmaker(engine)
    with sm() as s:  # a copy of the champion's record, as retention leaves an old version
        champ = s.scalars(select(ModelVersion).where(ModelVersion.building_id == live_service.building_id,
                                                     ModelVersion.status == "champion")
                          .options(undefer(ModelVersion.artifact))).one()
        version = max(m["version"] for m in live_service.versions) + 50
        s.add(ModelVersion(
            building_id=champ.building_id, version=version, kind=champ.kind, created_at=champ.created_at,
            data_start=champ.data_start, data_end=champ.data_end, data_digest=champ.data_digest,
            config=champ.config, metrics=champ.metrics, history=champ.history, gate=champ.gate, status="retired",
            status_reason="test copy", artifact=b"", policy_artifact=b"", artifacts_pruned_at=champ.created_at,
        ))
        s.commit()
    try:
        page = open_page()
        goto(page, f"#/buildings/{live_service.building_id}", "building")
        row = page.locator(f"#models tr[data-version='{version}']")
        assert "pruned" in row.inner_text() and row.locator("button.promote").count() == 0
        champion_row = page.locator(f"#models tr[data-version='{live_service.champion_version}']")
        assert "pruned" not in champion_row.inner_text()

        goto(page, f"#/buildings/{live_service.building_id}/models/{version}", "model")
        page.wait_for_selector("#pruned")
        assert "cannot be promoted" in page.locator("#pruned").inner_text()
        assert page.locator("button.promote").count() == 0 and page.locator("#chart-jacobian").count() == 0
        curves = chart_points(page, "chart-training")
        assert len(curves) == 2 and all(n >= 1 for n in curves)
    finally:
        with sm() as s:
            s.execute(delete(ModelVersion).where(ModelVersion.building_id == live_service.building_id,
                                                 ModelVersion.version == version))
            s.commit()
        engine.dispose()


def test_the_token_never_reaches_the_service_log(live_service: LiveService) -> None:
    """Runs last: every page above was loaded, every API call made; the access log has their URLs."""
    log = live_service.log.read_text()
    assert "GET /v1/dashboard/buildings" in log  # the access log is on
    assert live_service.admin_token not in log
