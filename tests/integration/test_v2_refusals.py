"""Refusals answered before routing keep KServe v2's error shape under /v2 and the service's elsewhere."""

from __future__ import annotations

from collections.abc import Callable

from service.settings import Settings
from tests.integration.conftest import running_app


async def test_refusals_before_routing_have_the_v2_shape_under_v2(settings_for: Callable[..., Settings]) -> None:
    async with running_app(settings_for(max_body_bytes=1000)) as (client, _):
        big = b"{" + b" " * 2000 + b"}"
        too_large = await client.post("/v2/models/vitapes-tag-synth/infer", content=big)
        assert too_large.status_code == 413
        body = too_large.json()
        assert body["code"] == "payload_too_large"
        assert isinstance(body["error"], str)
        assert "1000" in body["error"]
        unrouted = await client.get("/v2/nope")
        assert unrouted.status_code == 404
        assert unrouted.json()["code"] == "not_found"
        assert isinstance(unrouted.json()["error"], str)
        # everywhere else the service's own shape
        for answer in (await client.post("/predict", content=big), await client.get("/nope")):
            assert set(answer.json()["error"]) == {"code", "message"}


LOAD, UNLOAD = "/v2/repository/models/tiny-test/load", "/v2/repository/models/tiny-test/unload"
# (route, body, what the message names): what Triton's repository extension may send and this
# server does not do. Its answer must say so, not load from the folder as if nothing was asked.
UNSUPPORTED = [
    (LOAD, b"{not json", "not a JSON object"),
    (LOAD, b"\xff\xfe", "not a JSON object"),
    (LOAD, b'["parameters"]', "not a JSON object"),
    (LOAD, b'"{}"', "not a JSON object"),
    (LOAD, b'{"parameters": {"config": "{\\"max_batch_size\\": 4}"}}', "'config'"),
    (LOAD, b'{"parameters": {"file:1/model.onnx": "AAAA"}}', "'file:1/model.onnx'"),
    (LOAD, b'{"parameters": {"unload_dependents": false}}', "'unload_dependents'"),
    (LOAD, b'{"parameters": []}', "'parameters' is not a JSON object"),
    (LOAD, b'{"model": "other"}', "'model'"),
    (UNLOAD, b'{"parameters": {"unload_dependents": true}}', "'unload_dependents' = true"),
    (UNLOAD, b'{"parameters": {"unload_dependents": 0}}', "'unload_dependents' = 0"),
    (UNLOAD, b'{"parameters": {"config": "{}"}}', "'config'"),
    (UNLOAD, b"[[[[", "not a JSON object"),
]


async def test_a_load_or_unload_asking_what_the_server_does_not_do_is_refused(
    settings_for: Callable[..., Settings],
) -> None:
    async with running_app(settings_for()) as (client, state):
        served = state.loaded
        for url, body, named in UNSUPPORTED:
            answer = await client.post(url, content=body, headers={"content-type": "application/json"})
            assert answer.status_code == 400, (body, answer.text)
            assert answer.json()["code"] == "unsupported_request"
            message = answer.json()["error"]
            assert named in message, message
            if url == LOAD:
                assert "only from its folder (VITAPES_MODEL_REPOSITORY" in message
                assert "no uploaded files and no config overrides" in message
            else:
                assert "unloads only the model named" in message
        assert state.loaded is served  # nothing was reloaded, nothing unloaded
        assert (await client.get("/health/ready")).status_code == 200


async def test_a_load_or_unload_with_what_the_server_honours_goes_through(
    settings_for: Callable[..., Settings],
) -> None:
    async with running_app(settings_for()) as (client, state):
        for body in (b"", b"{}", b'{"parameters": {}}', b' {"parameters": {}} \n'):
            served = state.loaded
            answer = await client.post(LOAD, content=body, headers={"content-type": "application/json"})
            assert answer.status_code == 200, (body, answer.text)
            assert answer.json()["state"] == "ready"
            assert state.loaded is not served  # reloaded from the folder and swapped in
        # tritonclient's unload sends unload_dependents false on every call
        unloaded = await client.post(UNLOAD, json={"parameters": {"unload_dependents": False}})
        assert unloaded.status_code == 200, unloaded.text
        assert unloaded.json()["state"] == "unloaded"
        assert (await client.post(LOAD, json={})).json()["state"] == "ready"
