"""The base class of every model of the manifest's schema (vitapes_bundle/manifest.py and
vitapes_bundle/precisions.py).

It lives in a module of its own so that the manifest's models and the precisions' models, which the
manifest embeds, share one base without importing each other.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["Schema"]


class Schema(BaseModel):
    """Every key the exporter writes is modelled; an unknown key is an error, so the writer
    (model_export.export, which builds the manifest from these models) and the reader cannot drift."""

    model_config = ConfigDict(extra="forbid", frozen=True)
