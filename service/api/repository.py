"""The model repository over HTTP (Triton's repository extension) and GET /models.

POST /v2/repository/index lists every model the repository offers or the server serves;
POST /v2/repository/models/{name}/load loads (or reloads: a new version swaps in while the old
one finishes its work) and .../unload unloads; both need the API key when one is set, as the
gallery's writes do, and both refuse a body asking for what they would not do (400
unsupported_request: service/serving/repository.py's check_request). GET /models lists each model
with its version, state, engine and memory.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from service.api import auth, http_errors
from service.api.kserve import V2_ERRORS, V2Route
from service.api.offload import read_body
from service.serving.app_state import AppState
from service.serving.registry import Registry
from service.serving.repository import check_request

# A load or unload answers 400 for its own reasons, not for an image or a tensor.
CONTROL_ERRORS = {
    **V2_ERRORS,
    400: {
        **V2_ERRORS[400],
        "description": "a model that failed to load (load_failed), or a body asking for what the server does not "
        "do (unsupported_request): not a JSON object, or a parameter it does not honour",
    },
}


def router(state: AppState, registry: Registry) -> APIRouter:
    r = APIRouter(tags=["models"], route_class=V2Route)  # /v2/repository/*: the v2 error body
    settings, err, v2_err = state.settings, http_errors.ERROR_RESPONSES, V2_ERRORS
    reads, writes = auth.reads(settings), auth.writes(settings)

    @r.get("/models", responses={503: err[503]}, dependencies=reads)
    async def models() -> dict[str, Any]:
        """Every model offered or served: version, state (ready, loading, failed, unloaded), engine,
        the memory it took when it loaded, versions being loaded or retired, the last load's error."""
        state.require_started()
        return {"default": registry.default, "models": registry.index(), "problems": registry.problems}

    @r.post("/v2/repository/index", responses={503: v2_err[503]}, dependencies=reads)
    async def repository_index() -> list[dict[str, Any]]:
        """Triton's repository index: name, version, state and reason of every model."""
        state.require_started()
        return [
            {
                "name": m["name"],
                "version": m["version"] or (m["offered"] or {}).get("version"),
                "state": m["state"].upper(),
                "reason": m["error"] or "",
            }
            for m in registry.index()
        ]

    @r.post("/v2/repository/models/{name}/load", responses=CONTROL_ERRORS, dependencies=writes)
    async def load(name: str, request: Request) -> dict[str, Any]:
        """Load `name` as the repository offers it now, or reload it: the bundle is verified and its
        engine warmed beside the version served, then swapped in; a load that fails leaves the
        served version in place and says why (400 load_failed). Models come only from the
        server's folder: a body that is not a JSON object, or any of Triton's `parameters` (a
        `config` override, `file:` uploads), is refused (400 unsupported_request); no body, `{}`
        or `{"parameters": {}}` loads."""
        check_request(await read_body(request), "load")
        state.require_started()
        slot = await registry.load(name)
        return slot.describe()

    @r.post("/v2/repository/models/{name}/unload", responses=CONTROL_ERRORS, dependencies=writes)
    async def unload(name: str, request: Request) -> dict[str, Any]:
        """Stop serving `name`: requests admitted on it finish, new ones get 404 unknown_model. Of
        Triton's `parameters` only `unload_dependents: false` (tritonclient's default) is taken:
        no model here depends on another; any other, or a body that is not a JSON object, is
        refused (400 unsupported_request)."""
        check_request(await read_body(request), "unload")
        state.require_started()
        slot = await registry.unload(name)
        return slot.describe()

    return r
