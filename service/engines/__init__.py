"""Inference engines behind one small interface (`Engine`), one module a runtime, registered in
service.engines.registry.

The batcher calls `engine.infer`; the app builds the engine with `open_engine`, which `choose`s the
runtime and precision (service.engines.selection). Nothing outside this package imports a runtime.
"""

from service.engines.base import Engine
from service.engines.selection import Choice, choose, open_engine

__all__ = ["Choice", "Engine", "choose", "open_engine"]
