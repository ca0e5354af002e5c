"""Training's scalars for TensorBoard: the loss per head, the learning rate, the gradient norm,
steps/s, and the evaluation top-1 where a run measures one.

TensorBoard's event files are the field's convention (`tensorboard --logdir runs/NAME/tensorboard`).
The writer comes with the `tensorboard` package (the training extra); without it the run says so
once and trains on, since the scalars are for watching, not for the result.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


class ScalarLog:
    def __init__(self, log_dir: Path, start_step: int = 0) -> None:
        self.writer: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: torch's writer needs it
            logger.info("tensorboard is not installed: no scalars under %s (pip install tensorboard)", log_dir)
            return
        self.writer = SummaryWriter(str(log_dir), purge_step=start_step or None)

    def write(self, step: int, scalars: dict[str, float], group: str = "train") -> None:
        if self.writer is None:
            return
        for name, value in scalars.items():
            self.writer.add_scalar(f"{group}/{name}", value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
