"""The data verbs: `synth` (a generated data set), `no-contact-frame`, `examples`."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from model_export.cli.typed import Verb

Sensor = Literal["gelsight", "gelsight_mini"]  # synth.SENSORS, the simulated sensors


class SynthConfig(BaseModel):
    """A synthetic visuotactile data set: Touch-and-Go pairs, or robot grasps in the Calandra layout."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out: Path = Field(description="folder to write")
    n: int = Field(ge=1, description="number of visual/tactile pairs")
    seed: int = Field(0, description="seeds instances and contacts; same seed, same files")
    sensor: Sensor = "gelsight"
    task: Literal["material", "grasp"] = Field(
        "material", description="material: Touch-and-Go pairs; grasp: a camera frame and two GelSight jaws per grasp"
    )
    contacts: int = Field(8, ge=1, description="touches (grasps) per object instance")
    test_fraction: float = Field(
        0.2, ge=0, le=1, description="share of instances in test.txt (1: a set of queries only)"
    )
    workers: int = Field(2, ge=1, description="processes")
    located_touch: bool = Field(
        False,
        description="material task: the camera shows the touched surface beside a distractor, and the contact "
        "sits where the camera sees the touched one (ties camera and tactile locations; model_export/synth.py)",
    )
    located_layout: Literal["jittered", "halves", "halves-left"] = Field(
        "jittered",
        description="with located_touch: jittered puts the seam at 40-60% of the width; halves in the middle "
        "with the contact at 30-40% or 60-70%; halves-left as halves, the touched surface always on the left",
    )
    twins_only: bool = Field(
        False,
        description="material task: only the 8 categories whose feel has a twin (materials.TWIN_FEEL_IDS)",
    )
    progress: bool = Field(True, description="a progress bar on the terminal")

    @model_validator(mode="after")
    def _material_options(self) -> SynthConfig:
        if self.task == "grasp" and (self.twins_only or self.located_touch):
            raise ValueError("synth: --twins-only and --located-touch are options of --task material")
        return self


def synth(cfg: SynthConfig) -> int:
    if cfg.task == "grasp":
        from model_export.grasp_synth import generate_grasps

        stats = generate_grasps(
            cfg.out,
            n=cfg.n,
            seed=cfg.seed,
            sensor=cfg.sensor,
            per_object=cfg.contacts,
            test_fraction=cfg.test_fraction,
            workers=cfg.workers,
            progress=cfg.progress,
        )
    else:
        from model_export.materials import TWIN_FEEL_IDS
        from model_export.synth import generate

        stats = generate(
            cfg.out,
            n=cfg.n,
            seed=cfg.seed,
            sensor=cfg.sensor,
            contacts=cfg.contacts,
            test_fraction=cfg.test_fraction,
            workers=cfg.workers,
            located=cfg.located_touch,
            layout=cfg.located_layout,
            materials=TWIN_FEEL_IDS if cfg.twins_only else None,
            progress=cfg.progress,
        )
    print(json.dumps(stats))
    return 0


class NoContactFrameConfig(BaseModel):
    """A sensor's genuine no-contact frame (taxim's): the reference that tactile_reference subtracts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor: Sensor
    out: Path = Field(description="image file to write (.png keeps it lossless)")


def no_contact_frame(cfg: NoContactFrameConfig) -> int:
    from model_export.synth import write_no_contact_frame

    write_no_contact_frame(cfg.sensor, cfg.out)
    print(json.dumps({"sensor": cfg.sensor, "frame": str(cfg.out)}))
    return 0


class ExamplesConfig(BaseModel):
    """The few small example pairs of examples/ (generator and taxim frames)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out: Path = Field(Path("examples"), description="folder to write (its pair folders are replaced)")


def examples(cfg: ExamplesConfig) -> int:
    from model_export.examples import make_examples

    index = make_examples(cfg.out)
    sys.stdout.write(json.dumps({"pairs": [e["name"] for e in index], "out": str(cfg.out)}) + "\n")
    return 0


VERBS = (
    Verb(
        "synth",
        "generate a synthetic visuotactile data set (Touch-and-Go layout; task grasp: Calandra)",
        SynthConfig,
        synth,
    ),
    Verb(
        "no-contact-frame",
        "write a sensor's genuine no-contact frame (taxim's)",
        NoContactFrameConfig,
        no_contact_frame,
    ),
    Verb("examples", "write the example pairs of examples/", ExamplesConfig, examples),
)
