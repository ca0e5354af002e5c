"""The KServe v2 / Open Inference Protocol data plane, shared by HTTP (service/api/kserve.py) and
gRPC (service/api/grpc_v2.py): server and model metadata, readiness, and inference. The transports
only turn their wire format into a `V2Request` and a `V2Answer` back into theirs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from typing_extensions import override

from service.engines.registry import platform
from service.errors import NotReady
from service.serving.app_state import AppState
from service.serving.endpoint import Endpoint, Timing, Work
from service.serving.endpoints.v2_inputs import InputTensor, Offload, check_outputs, plan
from service.serving.loaded import Loaded

SERVER = {"name": "vitapes", "version": "1"}


@dataclass(frozen=True)
class RequestedOutput:
    name: str
    parameters: dict[str, Any] = field(default_factory=dict)  # per output (HTTP: `binary_data`)


@dataclass(frozen=True)
class V2Request:
    """An inference request as either transport received it. `outputs`: those asked for, in order
    (none: all of them). `offload` runs the reading of values off the event loop (the transport
    knows how large its body is)."""

    id: str | None
    inputs: list[InputTensor]
    parameters: dict[str, Any]
    outputs: list[RequestedOutput]
    offload: Offload


@dataclass(frozen=True)
class V2Answer:
    """The outputs asked for, in the order asked, by the model version that computed them, and the
    request they answer (an encoder reads how its outputs were asked for)."""

    model_name: str
    model_version: str
    outputs: dict[str, np.ndarray]
    request: V2Request


class Infer(Endpoint[V2Request, dict[str, np.ndarray]]):
    """ModelInfer: the model's preprocessed FP32 inputs or the sensors' raw frames
    (service/serving/endpoints/v2_inputs.py) -> the embedding and each head's logits."""

    def __init__(self, state: AppState, name: str) -> None:
        self.settings, self.name = state.settings, name

    @override
    def work(self, loaded: Loaded, parsed: V2Request) -> Work:
        check_outputs(loaded, [o.name for o in parsed.outputs])  # before computing, not after
        limits, max_pairs = self.settings.image_limits(), self.settings.max_pairs_per_request
        return plan(loaded, parsed.inputs, parsed.parameters, max_pairs, limits, parsed.offload)

    @override
    async def postprocess(
        self, loaded: Loaded, parsed: V2Request, outputs: dict[str, np.ndarray]
    ) -> dict[str, np.ndarray]:
        return outputs  # v2 answers the model's outputs as they are

    @override
    def answer(self, loaded: Loaded, parsed: V2Request, outcome: dict[str, np.ndarray], timing: Timing) -> V2Answer:
        wanted = check_outputs(loaded, [o.name for o in parsed.outputs])
        manifest = loaded.bundle.manifest
        return V2Answer(manifest.name, manifest.version, {n: outcome[n] for n in wanted}, parsed)


class DataPlane:
    """The v2 calls besides inference, as plain values each transport encodes."""

    def __init__(self, state: AppState) -> None:
        self.state = state

    def server_ready(self) -> bool:
        try:
            self.state.require_ready()
        except NotReady:
            return False
        return True

    def model_ready(self, name: str | None, version: str | None) -> Loaded:
        """The served version, or UnknownModel / NotReady."""
        return self.state.require(name or None, version or None)

    def model_metadata(self, name: str | None, version: str | None) -> dict[str, Any]:
        """{name, versions, platform, inputs, outputs}; each tensor {name, datatype, shape} with a
        dynamic batch (-1) first."""
        loaded = self.model_ready(name, version)
        m, signature = loaded.bundle.manifest, loaded.bundle.signature
        inputs = [{"name": t.name, "datatype": "FP32", "shape": [-1, *t.shape]} for t in signature.inputs.values()]
        outputs = [{"name": t.name, "datatype": "FP32", "shape": [-1, *t.shape]} for t in signature.outputs]
        return {
            "name": m.name,
            "versions": [m.version],
            "platform": platform(loaded.choice.runtime),  # the runtime serving it, as Triton names it
            "inputs": inputs,
            "outputs": outputs,
        }
