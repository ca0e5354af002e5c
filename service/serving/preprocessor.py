"""Image pairs as a request brings them (`RawPair`: encoded bytes or decoded frames) and the
`Preprocessor` that turns them into the model's input tensors: decode -> validate -> preprocess,
in a thread pool off the event loop, each error naming the pair and the image.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from service.errors import BadImage, DomainError, InvalidRequest, UnknownSensor
from service.serving.lanes import BULK, REALTIME
from service.serving.stage_cpu import StageCpu
from service.serving.threads import lower_priority
from vitapes_bundle.bundle import Bundle
from vitapes_bundle.preprocess import ImageLimits, InputSpec, check_prepared, decode_image, normalise, resize_rgb

# One image of a pair: encoded bytes (JPEG, PNG, ...), or a decoded (H, W, 3) uint8 RGB frame.
Frame = bytes | np.ndarray


@dataclass(frozen=True)
class RawPair:
    visual: Frame
    tactile: Frame
    tactile_b: Frame | None = None  # the second tactile sensor (jaw B): bundles with 6 tactile channels
    sensor: str | None = None  # whose no-contact frame `tactile` is taken against (vitapes_bundle/sensors.py)


class Preprocessor:
    """Decodes and preprocesses image pairs in a thread pool; errors name the pair and modality."""

    def __init__(self, bundle: Bundle, limits: ImageLimits, threads: int = 2, cpu: StageCpu | None = None) -> None:
        self.bundle = bundle
        self.cpu = cpu or StageCpu()
        # Built once: a request's pair looks its sensor's spec up (None: the training sensor's).
        self.tactile_specs: dict[str | None, InputSpec] = {None: bundle.tactile_spec}
        self.tactile_specs.update({name: bundle.tactile_spec_for(name) for name in bundle.sensors})
        self.specs = {"visual": bundle.visual_spec, "tactile": bundle.tactile_spec}
        if bundle.tactile_b_spec is not None:
            self.specs["tactile_b"] = bundle.tactile_b_spec
        self.fields = bundle.pair_fields
        self.channels = bundle.signature.tactile_channels
        self.limits = limits
        self.pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="decode", initializer=lower_priority)
        # A control loop's frames (the realtime lane) do not queue behind a bulk request's images:
        # their own thread, at the process's priority (the bulk decoders run below it).
        self.realtime_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode_rt")

    def check_fields(self, pairs: list[RawPair], item: str = "pairs") -> None:
        """`tactile_b` exactly when the model declares two tactile sensors (6 channels), and a `sensor`
        the model holds a frame for; else 422."""
        two = "tactile_b" in self.fields
        for i, p in enumerate(pairs):
            self._tactile_spec(p.sensor, f"{item}[{i}]")
            if two and p.tactile_b is None:
                raise InvalidRequest(
                    f"{item}[{i}].tactile_b: field required: this model declares {self.channels} "
                    "tactile channels (two sensors); send the second sensor's frame as 'tactile_b'"
                )
            if not two and p.tactile_b is not None:
                raise InvalidRequest(
                    f"{item}[{i}].tactile_b: not accepted: this model declares {self.channels} "
                    "tactile channels (one sensor); send only 'tactile'"
                )

    def _tactile_spec(self, sensor: str | None, where: str) -> InputSpec:
        if sensor in self.tactile_specs:
            return self.tactile_specs[sensor]
        try:
            self.bundle.tactile_spec_for(sensor)  # raises, saying which sensors there are
        except UnknownSensor as exc:
            raise UnknownSensor(f"{where}.sensor: {exc.message}") from None
        raise AssertionError(f"sensor {sensor!r} has a frame but no spec")  # tactile_specs holds them all

    def _one(self, data: Frame, modality: str, index: int, sensor: str | None, prepared: bool) -> np.ndarray:
        spec = self._tactile_spec(sensor, f"pairs[{index}]") if modality == "tactile" else self.specs[modality]
        try:
            if prepared and isinstance(data, bytes):
                check_prepared(data, spec)  # then the resize below is a no-op: the size matches
            return self._stages(data, spec)
        except DomainError as exc:
            raise type(exc)(f"pairs[{index}].{modality}: {exc.message}") from None
        except Exception as exc:  # cv2 can raise on pathological files: still the client's input
            raise BadImage(f"pairs[{index}].{modality}: could not decode the image ({type(exc).__name__})") from None

    def _stages(self, data: Frame, spec: InputSpec) -> np.ndarray:
        """vitapes_bundle.preprocess's preprocess_image (or preprocess_frame for a decoded frame),
        step by step, each step's CPU time added to its stage (service/serving/stage_cpu.py)."""
        started = time.thread_time()
        rgb = data if isinstance(data, np.ndarray) else decode_image(data, self.limits, spec.decode_fit)
        decoded = time.thread_time()
        resized = resize_rgb(rgb, spec.size, spec.resize)
        done_resizing = time.thread_time()
        tensor = normalise(resized, spec)
        self.cpu.add("decode", decoded - started)
        self.cpu.add("resize", done_resizing - decoded)
        self.cpu.add("normalise", time.thread_time() - done_resizing)
        return tensor

    async def tensors(self, pairs: list[RawPair], lane: str = BULK, prepared: bool = False) -> dict[str, np.ndarray]:
        """-> {"visual": (B, 3, H, W), "tactile": (B, C, H, W)} float32; C = 6 stacks `tactile`
        (channels 0-2) and `tactile_b` (3-5), each normalised by its own manifest entry. `lane`:
        the batcher's, whose pool decodes them. `prepared`: the client sent each image at the model's
        input size (vitapes_bundle.preprocess.prepare_png), which is checked (NotPrepared, 400)."""
        self.check_fields(pairs)
        loop = asyncio.get_running_loop()
        n = len(self.fields)
        pool = self.realtime_pool if lane == REALTIME else self.pool
        jobs = [
            loop.run_in_executor(pool, self._one, getattr(p, m), m, i, p.sensor, prepared)
            for i, p in enumerate(pairs)
            for m in self.fields
        ]
        arrays = await asyncio.gather(*jobs)
        tactile = np.stack(arrays[1::n])
        if n == 3:
            tactile = np.concatenate([tactile, np.stack(arrays[2::n])], axis=1)
        return {"visual": np.stack(arrays[0::n]), "tactile": tactile}

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.realtime_pool.shutdown(wait=False, cancel_futures=True)
