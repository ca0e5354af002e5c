"""The web page at `/` and offline API docs at `/docs` and `/redoc`.

The page is plain HTML, CSS and JavaScript (service/web/static/, no build step) that calls the same
HTTP API as any client. Swagger UI and ReDoc load their JavaScript and CSS from the app: the files
ship in the `fastapi-offline` package, so nothing is fetched from the internet (a lab without one
still gets working docs).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["install"]

STATIC = Path(__file__).resolve().parent / "static"
DOCS_ASSETS = "/docs-assets"
# Everything from this origin: ReDoc's sidebar shows a logo from its CDN, which this keeps the
# browser from even requesting. Inline script/style: the docs pages' init script and styled-components.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:"
)
PAGE_CSP = "default-src 'self'; img-src 'self' blob: data:"


def _docs_assets() -> Path:
    return Path(str(resources.files("fastapi_offline") / "static"))


def install(app: FastAPI, examples_dir: Path) -> None:
    """Mount the page, its static files, the examples (if `examples_dir` exists) and the docs.
    Create the app with docs_url=None and redoc_url=None: these routes replace FastAPI's CDN ones."""
    app.mount("/static", StaticFiles(directory=STATIC), name="web")
    app.mount(DOCS_ASSETS, StaticFiles(directory=_docs_assets()), name="docs-assets")
    if examples_dir.is_dir():
        app.mount("/examples", StaticFiles(directory=examples_dir), name="examples")
    openapi_url = app.openapi_url or "/openapi.json"
    oauth2_url = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(
            STATIC / "index.html", headers={"cache-control": "no-cache", "content-security-policy": PAGE_CSP}
        )

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")  # behind a proxy that strips a path prefix
        html = get_swagger_ui_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{oauth2_url}",
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
        )
        html.headers["content-security-policy"] = DOCS_CSP
        return html

    @app.get(oauth2_url, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        html = get_redoc_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
        html.headers["content-security-policy"] = DOCS_CSP
        return html
