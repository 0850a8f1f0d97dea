"""The interactive API docs at /docs, with Swagger UI served by the app itself.

FastAPI's default /docs page loads Swagger UI from a CDN, which an offline machine cannot reach.
The fastapi-offline package ships Swagger UI 5's files (it renders OpenAPI 3.1, which FastAPI
writes; the 4.x of swagger-ui-bundle said "Unable to render this definition"); only its static
folder is used here, with FastAPI's own page.
"""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS = "/docs-assets"
SWAGGER_UI_FILES = files("fastapi_offline") / "static"


def register(app: FastAPI) -> None:
    app.mount(ASSETS, StaticFiles(directory=str(SWAGGER_UI_FILES)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} API",
            swagger_js_url=f"{ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS}/favicon.png",
        )
