"""/docs in Chromium: Swagger UI renders FastAPI's OpenAPI 3.1 document from the app's own files,
and nothing on the page reaches beyond the machine."""

from __future__ import annotations

from urllib.parse import urlparse

import pytest
from browser_helpers import screenshot

pytestmark = pytest.mark.browser


def test_the_docs_page_renders_the_openapi_3_1_document_offline(page, server):
    outside: list[str] = []

    def only_this_server(route):
        if urlparse(route.request.url).hostname == "127.0.0.1":
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    page.route("**/*", only_this_server)
    page.goto(server.url("/docs"))
    page.wait_for_selector(".swagger-ui .opblock, .swagger-ui .errors-wrapper")
    text = page.inner_text("body")
    assert "Unable to render this definition" not in text
    assert page.locator(".swagger-ui .info .title").inner_text().startswith("Ladder")
    assert "OAS 3.1" in page.inner_text(".swagger-ui .info")
    # An operation of the contract, opened: its parameters and responses are described.
    op = page.locator(".opblock", has_text="/api/v1/assignments/{assignment_id}/labels").first
    op.locator(".opblock-summary").first.click()
    op.locator(".responses-wrapper").wait_for()
    assert "409" in op.inner_text()
    screenshot(page, "docs")
    assert outside == []
