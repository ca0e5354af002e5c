"""Service settings: environment variables with the VITAPES_ prefix (pydantic-settings).

Built by the caller and passed to create_app(); nothing reads the environment at import time.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.runtime_names import RUNTIME_NAMES, Precision
from service.serving.memory_budget import cgroup_memory_limit, default_budget
from vitapes_bundle.preprocess import ImageLimits

logger = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL_NAME = "vitapes-tag-synth"
DEFAULT_MODEL_DIR = REPO_ROOT / "models" / DEFAULT_MODEL_NAME


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VITAPES_", extra="ignore")

    model_dir: Path = Field(
        DEFAULT_MODEL_DIR, description="one model bundle to serve; when set, the repository is not read"
    )
    model_repository: Path = Field(
        REPO_ROOT / "models", description="folder of model bundles to serve (Triton's layout), unless model_dir is set"
    )
    default_model: str | None = Field(
        None,
        description="the model that answers a request naming none; unset: vitapes-tag-synth if served, else the first",
    )
    repository_poll_s: float = Field(
        0, ge=0, description="poll the repository this often, loading new versions and unloading removed models; 0: off"
    )
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535, description="port to bind")
    grpc_port: int = Field(8001, ge=0, le=65535, description="KServe v2 gRPC port on the same host; 0: no gRPC")
    max_batch_size: int = Field(8, ge=1, description="pairs per engine call at most")
    max_delay_ms: float = Field(5.0, ge=0, description="longest a queued request waits for others")
    max_queue_pairs: int = Field(64, ge=1, description="pairs waiting at most; beyond: 503")
    max_realtime_pairs: int = Field(
        0, ge=0, description="pairs the realtime lane holds at most, apart from the queue; 0 = 2 x max_batch_size"
    )
    bulk_pairs_under_realtime: int = Field(
        1,
        ge=1,
        description="bulk pairs a batch takes at most while a realtime request came within the last second "
        "(bounds a control loop's wait for the engine call in progress)",
    )
    stream_window: int = Field(
        2, ge=1, description="frames of one stream computed at once; a newer one waits, the newest kept"
    )
    request_timeout_ms: float = Field(10_000, gt=0, description="default deadline per request")
    max_pairs_per_request: int = Field(8, ge=1, description="pairs in one request at most; beyond: 413")
    max_image_bytes: int = Field(10 * 1024 * 1024, ge=1, description="encoded bytes per image")
    max_image_pixels: int = Field(40_000_000, ge=1, description="declared width x height per image")
    max_body_bytes: int = Field(64 * 1024 * 1024, ge=1, description="request body bytes at most")
    max_inflight_bytes: int = Field(
        0,
        ge=0,
        description="memory for request bodies in flight (each charged "
        "3x its length); 0 = the cgroup memory limit less 768 MiB, or 512 MiB "
        "without a limit",
    )
    body_timeout_s: float = Field(30.0, gt=0, description="the whole request body must arrive within this; else 408")
    keep_alive_s: int = Field(5, ge=1, description="idle keep-alive connections are closed after this")
    max_connections: int = Field(1024, ge=1, description="open connections at most; beyond: 503 and close")
    engine_timeout_s: float = Field(
        30.0, gt=0, description="an engine call that takes longer fails its batch (watchdog)"
    )
    runtime: str = Field(
        "auto",
        description="inference runtime: auto or a runtime of the engine registry (service/engines/registry.py); "
        "auto: the fastest verified runtime/precision on this machine",
    )
    precision: Literal["auto", Precision] = Field(
        "auto",
        description="model precision; int8 is the bundle's quantised model, bf16 an OpenVINO mode, "
        "fp16 a TensorRT mode; auto: the fastest the bundle marks as verified",
    )
    variant: Literal["fp32", "int8"] | None = Field(
        None, description="deprecated old name of VITAPES_PRECISION", deprecated=True
    )
    providers: str = Field(
        "auto",
        description="ONNX Runtime execution providers, comma-separated, "
        "or 'auto' (TensorRT/CUDA when this build has them, else CPU)",
    )
    engine_probe: Literal["auto", "cached", "always", "off"] = Field(
        "auto",
        description="auto: time the candidate engines at start-up unless this machine's measurements are "
        "cached in data_dir; cached: only use cached ones; always: time them at every start; off: the ranking",
    )
    intra_op_threads: int = Field(0, ge=0, description="engine threads; 0 = the runtime's default (all cores)")
    engine_workers: int = Field(1, ge=1, description="batches computed concurrently (OpenVINO: streams)")
    decode_threads: int = Field(0, ge=0, description="image decoding threads; 0 = the cores given to the process")
    malloc_arenas: int = Field(
        2,
        ge=0,
        description="glibc malloc arenas at most: few keep the memory from growing as model versions are "
        "swapped; 0 = glibc's default (8 a core)",
    )
    sensor_frames: Path | None = Field(
        None,
        description="folder of tactile sensors' no-contact frames "
        "(<name>.png or .jpg) for a model fed difference frames: adds sensors a "
        "request may name, or replaces a bundled frame with this unit's own",
    )
    data_dir: Path = Field(Path("var"), description="run-time references")
    examples_dir: Path = Field(
        REPO_ROOT / "examples",
        description="example image pairs the web page at / "
        "offers (served under /examples/); none offered when the folder is missing",
    )
    gallery_url: SecretStr | None = Field(
        None,
        description="postgresql://... : run-time references in a "
        "database every replica shares; unset: a file under data_dir",
    )
    gallery_resync_s: float = Field(
        1.0,
        gt=0,
        le=60,
        description="with gallery_url, how often each replica checks the gallery version besides LISTEN/NOTIFY",
    )
    gallery_ann_threshold: int = Field(
        50_000,
        ge=1,
        description="with gallery_url on a database with "
        "pgvector: from this many run-time references on, nearest references "
        "come from its HNSW index; below it, and without pgvector, the exact "
        "search in memory",
    )
    gallery_ann_ef_search: int = Field(
        100,
        ge=1,
        le=1000,
        description="pgvector's hnsw.ef_search for those "
        "searches (at least the matches asked for): higher is slower, with "
        "better recall",
    )
    api_key: SecretStr | None = Field(None, description="bearer key required for reference mutations")
    api_keys: SecretStr | None = Field(
        None, description="more accepted keys, comma-separated (a rotation: old and new accepted at once)"
    )
    api_key_scope: Literal["writes", "all"] = Field(
        "writes", description="writes: only reference mutations need a key; all: every endpoint but the probes and docs"
    )
    open_writes: bool = Field(
        False,
        description="allow reference mutations without an API key on a bind beyond loopback "
        "(by default they answer 403 there)",
    )
    drain_s: float = Field(10.0, ge=0, description="on SIGTERM, time allowed to finish queued work")
    warmup: bool = Field(True, description="run the engine at every batch size up to the max before ready")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["text", "json"] = "text"

    @field_validator("runtime")
    @classmethod
    def _known_runtime(cls, value: str) -> str:
        """The choices are the names the engine registry registers under (service.runtime_names, a
        leaf: the engines package imports these settings)."""
        accepted = ("auto", *RUNTIME_NAMES)
        if value not in accepted:
            raise ValueError(f"unknown runtime {value!r}; VITAPES_RUNTIME accepts {' | '.join(accepted)}")
        return value

    def inflight_budget(self) -> int:
        """The memory budget in bytes: the setting, or derived from the cgroup limit."""
        return self.max_inflight_bytes or default_budget(cgroup_memory_limit())

    @model_validator(mode="after")
    def _old_names(self) -> Settings:
        variant = self.__dict__.get("variant")
        if variant is not None:
            warnings.warn("VITAPES_VARIANT is deprecated; use VITAPES_PRECISION", DeprecationWarning, stacklevel=2)
            logger.warning("VITAPES_VARIANT is deprecated; use VITAPES_PRECISION (now %s)", variant)
            if self.precision == "auto":
                self.__dict__["precision"] = variant
                if self.runtime == "auto":
                    self.__dict__["runtime"] = "onnxruntime"  # what VARIANT used to mean
        return self

    @model_validator(mode="after")
    def _limits_agree(self) -> Settings:
        if self.max_pairs_per_request > self.max_batch_size:
            raise ValueError(
                "max_pairs_per_request must be <= max_batch_size (a request's pairs stay together in one batch)"
            )
        if self.max_queue_pairs < self.max_batch_size:
            raise ValueError("max_queue_pairs must be >= max_batch_size")
        url = self.gallery_url.get_secret_value() if self.gallery_url else None
        if url is not None and not url.startswith(("postgresql://", "postgres://")):
            raise ValueError("gallery_url must be a postgresql:// (or postgres://) URL, or unset for the file store")
        if self.api_key_scope == "all" and not (self.api_key or self.api_keys):
            raise ValueError("api_key_scope=all needs VITAPES_API_KEY or VITAPES_API_KEYS to be set")
        if self.max_delay_ms >= self.request_timeout_ms:
            raise ValueError("max_delay_ms must be shorter than request_timeout_ms")
        return self

    @property
    def single_model(self) -> bool:
        """VITAPES_MODEL_DIR was given: serve that bundle alone."""
        return "model_dir" in self.model_fields_set

    def image_limits(self) -> ImageLimits:
        return ImageLimits(self.max_image_bytes, self.max_image_pixels)


def cores_available() -> int:
    """The cores this process may run on (its CPU affinity; a container's cpuset), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
