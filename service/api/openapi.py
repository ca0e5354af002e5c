"""The parts of the OpenAPI document FastAPI cannot derive itself: request bodies parsed by hand
(JSON or multipart) and the per-bundle details of the served schema (the sensors it takes, whether
`tactile_b` is required, the settings' `maxItems`)."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from service.api import kserve
from service.api.parsing import IMAGE_FIELDS, form_options
from service.api.schemas import TACTILE_B, EmbedRequest, ImagePair, PredictRequest, ReferencesAdd
from service.serving.registry import offered
from service.settings import Settings
from vitapes_bundle.bundle import Manifest, read_manifest
from vitapes_bundle.sensors import frame_files


def body_schema(model: type[BaseModel], multipart: bool) -> dict[str, Any]:
    """The request body of a route parsed by hand: JSON per the model; multipart with one pair's
    files and the model's options as text fields, with the JSON schema's own types and limits."""
    content: dict[str, Any] = {"application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}
    if multipart:
        file = {"type": "string", "format": "binary", "description": "an encoded JPEG/PNG/WebP/BMP image file"}
        props: dict[str, Any] = dict.fromkeys(IMAGE_FIELDS, file)
        props["tactile_b"] = {**file, "description": TACTILE_B}
        props["sensor"] = ImagePair.model_json_schema()["properties"]["sensor"]
        options = model.model_json_schema()["properties"]
        props.update({k: options[k] for k in form_options(model)})
        content["multipart/form-data"] = {
            "schema": {
                "type": "object",
                "required": list(IMAGE_FIELDS),
                "properties": props,
                "additionalProperties": False,
            }
        }
    return {"requestBody": {"required": True, "content": content}}


def _json_pair_bodies(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """JSON's schemas of one pair: ImagePair and ReferenceIn."""
    schemas = spec["components"]["schemas"]
    return [schemas["ImagePair"], schemas["ReferenceIn"]]


def _form_bodies(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Each multipart form's schema (one pair as files and text fields)."""
    forms = []
    for item in spec["paths"].values():
        for operation in item.values():
            form = operation.get("requestBody", {}).get("content", {}).get("multipart/form-data")
            if form is not None:
                forms.append(form["schema"])
    return forms


def _sensor_field(spec: dict[str, Any], sensors: list[str]) -> None:
    """`sensor` exists only for a bundle fed difference frames (preprocess.tactile_reference), and
    takes the names of the sensors it serves: JSON's may also be null, a form's is a plain string."""
    named = {"type": "string", "enum": sensors}
    for body in _json_pair_bodies(spec):
        prop = body["properties"].pop("sensor")
        if sensors:
            body["properties"]["sensor"] = {**prop, "anyOf": [named, {"type": "null"}]}
    for body in _form_bodies(spec):
        prop = body["properties"].pop("sensor")
        if sensors:
            body["properties"]["sensor"] = {**named, "description": prop["description"]}
    frame = spec["paths"].get("/model/sensors/{name}", {}).get("get")
    if frame is not None and sensors:
        frame["parameters"][0]["schema"]["enum"] = sensors


def served_manifests(settings: Settings) -> list[Manifest]:
    """The manifests of the models the settings offer (VITAPES_MODEL_DIR's, or the repository's):
    read from the files, as the schema is served before any model loads."""
    return [read_manifest(entry.path) for entry in offered(settings)[0].values()]


def served_sensors(settings: Settings, manifests: list[Manifest]) -> list[str]:
    """The sensor names a request may send: the bundles' frames and VITAPES_SENSOR_FRAMES' files."""
    references = [m.preprocess.tactile_reference for m in manifests if m.preprocess.tactile_reference]
    if not references:
        return []
    folder = settings.sensor_frames
    extra = {f.stem for f in frame_files(folder)} if folder is not None else set()
    return sorted({name for r in references for name in r.frames} | extra)


def _second_tactile_frame(spec: dict[str, Any], channels: set[int]) -> None:
    """`tactile_b` is required by a bundle with 6 tactile channels and refused by any other: the
    served schema says which, for the bundles it serves (the field's description says why); with
    models of both kinds it stays optional."""
    if channels == {3, 6}:
        return
    for body in _json_pair_bodies(spec) + _form_bodies(spec):
        if channels == {6}:
            prop = body["properties"]["tactile_b"]
            if "anyOf" in prop:  # the model's `str | None`: here a string it must be
                body["properties"]["tactile_b"] = {**prop["anyOf"][0], "description": prop.get("description", "")}
            body["required"] = [*body.get("required", []), "tactile_b"]
        else:
            body["properties"].pop("tactile_b", None)


def attach_openapi(app: FastAPI, settings: Settings) -> None:
    """Request bodies parsed by hand (JSON or multipart) still get their schemas in components, with
    the limits of the settings in effect (`maxItems` of pairs)."""
    extra = (PredictRequest, EmbedRequest, ReferencesAdd, kserve.InferRequest)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for model in extra:
            full = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in full.pop("$defs", {}).items():
                schemas.setdefault(name, sub)
            schemas[model.__name__] = full
        for model in (PredictRequest, EmbedRequest):
            schemas[model.__name__]["properties"]["pairs"]["maxItems"] = settings.max_pairs_per_request
        manifests = served_manifests(settings)
        _second_tactile_frame(spec, {m.architecture.tactile_channels for m in manifests})
        _sensor_field(spec, served_sensors(settings, manifests))
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
