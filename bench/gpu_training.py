"""The GPU session's data, probe and training runs (bench/gpu_session.py, steps 3 to 5): each a
`python -m model_export` verb run with its config object, in this process or under torchrun."""

from __future__ import annotations

import io
import json
import logging
import shlex
import shutil
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from bench.gpu_settings import RECIPE, Session, Settings, Skipped
from model_export.cli.data_verbs import NoContactFrameConfig, SynthConfig
from model_export.training.options import TrainConfig

logger = logging.getLogger("bench.gpu_session")


def cli(verb: str, config: BaseModel) -> str:
    """`python -m model_export VERB` with `config`, in this process; returns what it printed. Its
    progress bars (stderr) are dropped, except the tail of them when the command fails."""
    from model_export.cli.verbs import verb_named

    out, err = io.StringIO(), io.StringIO()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            code = verb_named(verb).run(config)
    except (Exception, SystemExit) as exc:
        raise RuntimeError(f"model_export {verb} failed: {exc!r}; stderr tail: {err.getvalue()[-1500:]}") from exc
    if code:
        raise RuntimeError(f"model_export {verb} exited {code}; stderr tail: {err.getvalue()[-1500:]}")
    return out.getvalue()


def last_json(text: str) -> dict[str, Any]:
    """The last line of a command's output that is a JSON object."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            value = json.loads(line)
            if isinstance(value, dict):
                return value
    return {}


def command_line(verb: str, config: BaseModel) -> str:
    """The command that reruns a step: the verb with the flags of its config's values."""
    from model_export.cli.typed import flags

    return shlex.join(["python", "-m", "model_export", verb, *flags(config)])


# -- 3. data -----------------------------------------------------------------------------------
def synth_sets(settings: Settings) -> dict[str, SynthConfig]:
    """Folder name -> `synth` config: the model cards' training set and evaluation sets."""
    s, d = settings.scale, settings.data
    evaluation = {"n": s.eval_n, "seed": 1, "contacts": 4, "test_fraction": 0.5, "workers": s.workers}
    return {
        "train": SynthConfig(out=d / "train", n=s.train_n, seed=0, test_fraction=0.1, workers=s.workers),
        "eval_gelsight": SynthConfig(out=d / "eval_gelsight", **evaluation),
        "eval_mini": SynthConfig(out=d / "eval_mini", sensor="gelsight_mini", **evaluation),
    }


def is_made_by(config: SynthConfig) -> bool:
    """Whether `config.out` holds a finished `synth` of this config (its synth.json, written last)."""
    meta_file = config.out / "synth.json"
    if not meta_file.is_file():
        return False
    meta = json.loads(meta_file.read_text())
    want = config.model_dump(include={"n", "seed", "sensor", "contacts", "test_fraction"})
    return all(meta.get(k) == v for k, v in want.items()) and not meta.get("located_touch")


def make_set(name: str, config: SynthConfig) -> dict[str, Any]:
    if is_made_by(config):
        return {"command": command_line("synth", config), "reused": True}
    shutil.rmtree(config.out, ignore_errors=True)
    stats = last_json(cli("synth", config.model_copy(update={"progress": False})))
    logger.info("synth %s: %s", name, stats)
    return {"command": command_line("synth", config), "reused": False, "stats": stats}


def data(settings: Settings) -> dict[str, Any]:
    result: dict[str, Any] = {"frames": {}}
    for sensor, path in settings.frames.items():
        frame = NoContactFrameConfig(sensor=sensor, out=path)
        if not path.is_file():
            cli("no-contact-frame", frame)
        result["frames"][sensor] = command_line("no-contact-frame", frame)
    for name, config in synth_sets(settings).items():
        result[name] = make_set(name, config)
    return result


# -- 4. probe and planning ---------------------------------------------------------------------
def train_config(
    settings: Settings, preset: str, seed: int, steps: int, warmup: int, out: Path, max_minutes: float
) -> TrainConfig:
    """`train` with models/SCALING.md's recipe, on `settings.device`."""
    s = settings.scale
    return TrainConfig(
        data=settings.data / "train",
        out=out,
        preset=preset,
        img_size=s.img_size,
        tactile_reference=settings.frames["gelsight"],
        sensor_aug=RECIPE["sensor_aug"],
        steps=steps,
        batch_size=s.batch_size,
        lr=RECIPE["lr"],
        warmup_steps=warmup,
        seed=seed,
        save_every=steps,
        threads=settings.threads,
        device=settings.device,
        max_minutes=round(max_minutes, 2),
        bf16=s.bf16,
        progress=False,
    )


def train_once(config: TrainConfig, device: str) -> dict[str, Any]:
    """Train from scratch into `config.out` (emptied first: `train` would resume from its last.*)."""
    import torch

    out = config.out
    shutil.rmtree(out, ignore_errors=True)
    cuda = torch.device(device).type == "cuda"
    gpus = torch.cuda.device_count() if cuda else 0
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    start = time.monotonic()
    if gpus > 1:  # one process a GPU, the global batch shared (docs/models.md)
        command = torchrun_train(config, gpus)
    else:
        cli("train", config)
        command = command_line("train", config)
    wall = time.monotonic() - start
    meta = json.loads((out / "final.json").read_text())
    result = {
        "command": command,
        "processes": max(gpus, 1),
        "steps_done": int(meta["step"]),
        "loop_s": round(float(meta["elapsed_s"]), 2),
        "wall_s": round(wall, 2),
        "setup_s": round(wall - float(meta["elapsed_s"]), 2),
        "steps_per_s": round(int(meta["step"]) / max(float(meta["elapsed_s"]), 1e-9), 3),
    }
    if cuda and gpus == 1:  # a torchrun run's memory is its processes', not this one's
        result["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
        torch.cuda.empty_cache()
    return result


def torchrun_train(config: TrainConfig, processes: int) -> str:
    """`train` as data-parallel processes under torchrun, its config written beside the run; the
    command it ran."""
    from model_export.cli.typed import write_config

    path = write_config(config, config.out.parent / f"{config.out.name}.yaml")
    argv = ["torchrun", "--standalone", f"--nproc-per-node={processes}", "-m", "model_export", "train"]
    argv += ["--config", str(path)]
    launcher = [sys.executable, "-m", "torch.distributed.run", *argv[1:]]  # torchrun, with this Python
    done = subprocess.run(launcher, capture_output=True, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"{shlex.join(argv)} exited {done.returncode}; stderr tail: {done.stderr[-1500:]}")
    return shlex.join(argv)


def probe(session: Session) -> dict[str, Any]:
    """Each run's preset trained a few steps: its steps/s (warm-up included, so on the low side)
    and what a run costs beside its steps (data loading, model, checkpoint)."""
    settings = session.settings
    steps = settings.scale.probe_steps
    result: dict[str, Any] = {}
    for preset in dict.fromkeys(p for p, _ in settings.runs):
        out = settings.work / "runs" / f"probe_{preset}"
        result[preset] = train_once(train_config(settings, preset, 0, steps, 1, out, 0.0), settings.device)
        shutil.rmtree(out, ignore_errors=True)
    return result


def plan_steps(
    remaining_s: float,
    costs: list[tuple[float, float]],
    recipe_steps: int,
    min_steps: int,
    margin: float = 0.95,
    reserve_s: float = 10.0,
) -> int:
    """Steps for the first of the remaining runs, each given as (steps/s, seconds beside its steps):
    every run gets the same fraction of `recipe_steps` (all of it where the time allows), within
    `margin` of the time left after their fixed costs and `reserve_s`. 0: not even `min_steps` fit."""
    loop_s = margin * (remaining_s - reserve_s - sum(fixed for _, fixed in costs))
    needed = sum(recipe_steps / rate for rate, _ in costs)
    fraction = min(1.0, max(0.0, loop_s) / needed)
    steps = int(recipe_steps * fraction)
    return steps if steps >= min_steps else 0


# -- 5. the runs -------------------------------------------------------------------------------
class Runs:
    """Plans, trains and evaluates the runs in order, learning steps/s and costs as they go.

    A probe's steps/s is on the low side (its few steps carry the first steps' warm-up and the
    checkpoint writes); once a preset has run, the ratio of its run's rate to its probe's corrects
    the probes of the presets yet to run, so that two seeds of one preset get alike plans."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.settings = session.settings
        probes = session.summary.get("probe", {})
        self.probed = {p: float(r["steps_per_s"]) for p, r in probes.items()}
        self.measured: dict[str, float] = {}
        # Data loading dominates a run's fixed cost, the same for every preset; the first probe's
        # includes building the training set's cache, so the least one is the estimate.
        self.setup_s = min(float(r["setup_s"]) for r in probes.values())
        self.eval_s = self.settings.scale.eval_estimate_s

    def rate(self, preset: str) -> float:
        if preset in self.measured:
            return self.measured[preset]
        ratios = [self.measured[p] / self.probed[p] for p in self.measured]
        return self.probed[preset] * (min(ratios) if ratios else 1.0)

    def costs(self, pending: list[tuple[str, int]]) -> list[tuple[float, float]]:
        return [(self.rate(p), self.setup_s + self.eval_s) for p, _ in pending]

    def plan(self, pending: list[tuple[str, int]]) -> tuple[int, int, float]:
        """(steps, warm-up steps, --max-minutes) for pending[0], sharing the time left with as many
        of the runs after it as still get `min_steps` each (the later ones are then skipped)."""
        s = self.settings.scale
        costs = self.costs(pending)
        shares = (
            plan_steps(self.session.remaining(), costs[:k], s.recipe_steps, s.min_steps)
            for k in range(len(costs), 0, -1)
        )
        steps = next((n for n in shares if n), 0)
        if steps == 0:
            raise Skipped(f"under {s.min_steps} steps fit in the {self.session.remaining():.0f} s left")
        warmup = max(1, round(s.warmup_steps * steps / s.recipe_steps))
        rate, fixed = self.costs(pending)[0]
        limit_s = min(1.3 * steps / rate + 10, self.session.remaining() - fixed)
        return steps, warmup, max(limit_s, 6.0) / 60

    def one(self, pending: list[tuple[str, int]]) -> dict[str, Any]:
        preset, seed = pending[0]
        name = f"{preset}_s{seed}"
        steps, warmup, max_minutes = self.plan(pending)
        out = self.settings.work / "runs" / name
        config = train_config(self.settings, preset, seed, steps, warmup, out, max_minutes)
        train = train_once(config, self.settings.device)
        self.measured[preset] = train["steps_per_s"]
        self.setup_s = min(self.setup_s, train["setup_s"])
        result = self.describe(preset, seed, steps, warmup, train)
        result.update(self.evaluate(out))
        self.session.summary["runs"][name] = result
        self.session.write_json(f"run_{name}.json", result)
        return {"partial_reason": "trained, evaluation failed"} if "eval_error" in result else {}

    def describe(self, preset: str, seed: int, steps: int, warmup: int, train: dict[str, Any]) -> dict[str, Any]:
        s = self.settings.scale
        differences = [RECIPE["precision"]] if s.bf16 else []
        if steps != RECIPE["steps"] or warmup != RECIPE["warmup_steps"]:
            differences.append(f"{steps} steps, warm-up {warmup}, in place of {RECIPE['steps']} and 100")
        if train["steps_done"] < steps:
            differences.append(f"stopped by --max-minutes at step {train['steps_done']}: schedule unfinished")
        if s.img_size is not None or s.batch_size != RECIPE["batch_size"]:
            differences.append(f"dry run: {s.img_size}px images, batch {s.batch_size}, {s.train_n} training pairs")
        return {
            "preset": preset,
            "seed": seed,
            "recipe": RECIPE,
            "steps_planned": steps,
            "warmup_steps": warmup,
            "steps_match_recipe": self.is_recipe(steps, warmup, train["steps_done"]),
            "stopped_by_time_limit": train["steps_done"] < steps,
            "differences": differences,
            "train": train,
        }

    def is_recipe(self, steps: int, warmup: int, done: int) -> bool:
        recipe = (RECIPE["steps"], RECIPE["warmup_steps"], RECIPE["steps"])
        return (steps, warmup, done) == recipe and not self.settings.dry_run

    def evaluate(self, out: Path) -> dict[str, Any]:
        """The card's evaluation set with its GelSight Mini twin; a failure is recorded, not raised."""
        from bench.torch_eval import evaluate_checkpoint

        start = time.monotonic()
        try:
            report = evaluate_checkpoint(
                out / "final.safetensors",
                self.settings.data / "eval_gelsight",
                self.settings.data / "eval_mini",
                {"gelsight_mini": self.settings.frames["gelsight_mini"]},
                self.settings.device,
            )
        except Exception as exc:
            logger.exception("evaluation of %s failed", out)
            return {"eval_error": f"{exc!r}"[:2000]}
        self.eval_s = time.monotonic() - start
        report["seconds"] = round(self.eval_s, 2)
        logger.info("evaluated %s: %s", out.name, {k: v for k, v in report.items() if "top1" in k})
        return {"eval": report}


def run_all(session: Session) -> None:
    runs = list(session.settings.runs)
    planner = Runs(session) if session.status("probe") == "done" else None
    for i, (preset, seed) in enumerate(runs):
        pending = runs[i:]

        def one(pending: list[tuple[str, int]] = pending) -> dict[str, Any]:
            if planner is None:
                raise Skipped("needs probe")
            return planner.one(pending)

        session.step(f"{preset}_s{seed}", one, needs=("data", "probe"), store=False)
