"""`python -m model_export {synth,no-contact-frame,examples,train,export,quantize,check-precisions,decode-check,
references,evaluate,from-onnx,ablate}`:
see each verb's --help."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from model_export.config import ConfigError
from model_export.synth import SENSORS  # the simulated sensors' names, one home


def cmd_synth(args: argparse.Namespace) -> int:
    if args.task == "grasp" and (args.twins_only or args.located_touch):
        raise SystemExit("synth: --twins-only and --located-touch are options of --task material")
    if args.task == "grasp":
        from model_export.grasp_synth import generate_grasps

        print(
            json.dumps(
                generate_grasps(
                    Path(args.out),
                    n=args.n,
                    seed=args.seed,
                    sensor=args.sensor,
                    per_object=args.contacts,
                    test_fraction=args.test_fraction,
                    workers=args.workers,
                )
            )
        )
        return 0
    from model_export.materials import TWIN_FEEL_IDS
    from model_export.synth import generate

    stats = generate(
        Path(args.out),
        n=args.n,
        seed=args.seed,
        sensor=args.sensor,
        contacts=args.contacts,
        test_fraction=args.test_fraction,
        workers=args.workers,
        located=args.located_touch,
        layout=args.located_layout,
        materials=TWIN_FEEL_IDS if args.twins_only else None,
    )
    print(json.dumps(stats))
    return 0


def add_synth(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "synth",
        help="generate a synthetic visuotactile data set (Touch-and-Go layout; "
        "--task grasp: robot grasps in the Calandra layout)",
    )
    p.add_argument("--out", required=True, help="folder to write")
    p.add_argument("--n", type=int, required=True, help="number of visual/tactile pairs")
    p.add_argument("--seed", type=int, default=0, help="seeds instances and contacts; same seed, same files")
    p.add_argument("--sensor", choices=SENSORS, default="gelsight")
    p.add_argument(
        "--task",
        choices=["material", "grasp"],
        default="material",
        help="material: Touch-and-Go pairs; grasp: a camera frame and two GelSight jaws per grasp",
    )
    p.add_argument("--contacts", type=int, default=8, help="touches (grasps) per object instance")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of instances in test.txt")
    p.add_argument("--workers", type=int, default=2, help="processes")
    p.add_argument(
        "--located-touch",
        action="store_true",
        help="material task: the camera shows the touched surface beside a distractor, and the "
        "contact sits where the camera sees the touched one (ties camera and tactile "
        "locations; see model_export/synth.py)",
    )
    p.add_argument(
        "--located-layout",
        choices=["jittered", "halves", "halves-left"],
        default="jittered",
        help="with --located-touch: jittered puts the seam at 40-60%% of the width and the contact "
        "at least 4%% clear of it; halves puts the seam in the middle and the contact at "
        "30-40%% or 60-70%%; halves-left as halves with the touched surface always on the "
        "left (a curriculum's first stage; synth.LOCATED_LAYOUTS)",
    )
    p.add_argument(
        "--twins-only",
        action="store_true",
        help="material task: only the 8 categories whose feel has a twin (materials.TWIN_FEEL_IDS), "
        "where on located data only the contact's place gives the label",
    )
    p.set_defaults(func=cmd_synth)


def cmd_no_contact_frame(args: argparse.Namespace) -> int:
    from model_export.synth import write_no_contact_frame

    write_no_contact_frame(args.sensor, Path(args.out))
    print(json.dumps({"sensor": args.sensor, "frame": args.out}))
    return 0


def add_no_contact_frame(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "no-contact-frame",
        help="write a sensor's genuine no-contact frame (taxim's), the "
        "reference that --tactile-reference and a bundle's sensors/ subtract",
    )
    p.add_argument("--sensor", choices=SENSORS, required=True)
    p.add_argument("--out", required=True, help="image file to write (.png keeps it lossless)")
    p.set_defaults(func=cmd_no_contact_frame)


def cmd_examples(args: argparse.Namespace) -> int:
    from model_export.examples import make_examples

    index = make_examples(Path(args.out))
    print(json.dumps({"pairs": [e["name"] for e in index], "out": args.out}))
    return 0


def add_examples(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("examples", help="write the few small example pairs of examples/ (generator and taxim frames)")
    p.add_argument("--out", default="examples", help="folder to write (its pair folders are replaced)")
    p.set_defaults(func=cmd_examples)


def cmd_train(args: argparse.Namespace) -> int:
    from model_export.config import preset
    from model_export.train import TrainOptions, train

    _require_paths(data=args.data, init=args.init, tactile_reference=args.tactile_reference, teacher=args.teacher)
    overrides = {
        k: v
        for k, v in {
            "img_size": args.img_size,
            "modalities": args.modalities,
            "local_pe": args.local_pe,
            "global_pe": args.global_pe,
            "stem": args.stem,
            "sinusoid_scale": args.sinusoid_scale,
        }.items()
        if v is not None
    }
    cfg = preset(args.preset, **overrides, **pruning_of(args))
    opts = TrainOptions(
        data=Path(args.data),
        out=Path(args.out),
        mode=args.mode.replace("-", "_"),
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps,
        seed=args.seed,
        bf16=not args.no_bf16,
        threads=args.threads,
        max_minutes=args.max_minutes,
        init=Path(args.init) if args.init else None,
        tactile_sensors=args.tactile_sensors,
        augment=args.augment,
        init_heads=args.init_heads,
        init_blocks=[int(b) for b in args.init_blocks.split(",")] if args.init_blocks else None,
        sensor_aug=args.sensor_aug,
        save_every=args.save_every,
        sensor=args.sensor or "",
        tied_geometry={"auto": None, "yes": True, "no": False}[args.tied_geometry],
        twins_first=args.twins_first,
        tactile_reference=Path(args.tactile_reference) if args.tactile_reference else None,
        device=args.device,
        teacher=Path(args.teacher) if args.teacher else None,
        distill_weight=args.distill_weight,
        distill_temperature=args.distill_temperature,
        distill_embedding_weight=args.distill_embedding_weight,
    )
    final = train(cfg, opts)
    print(json.dumps({"checkpoint": str(final.with_suffix(".safetensors"))}))
    return 0


def _require_paths(**paths: str | None) -> None:
    """Refuse a named input that is not there before any data is read or a model built: minutes
    later, it would end in a traceback."""
    for option, value in paths.items():
        if value is not None and not Path(value).exists():
            raise SystemExit(f"--{option.replace('_', '-')} {value}: no such file or folder")


def add_train(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("train", help="train ViTaPEs (supervised, MAE pretraining, or linear probe)")
    p.add_argument(
        "--data",
        required=True,
        help="data folder: Touch-and-Go, Calandra grasp (*.h5), ObjectFolder Real or YCB-Slide layout (detected)",
    )
    p.add_argument("--out", required=True, help="run folder: checkpoints last.* and final.*; resumes")
    p.add_argument("--mode", choices=["supervised", "mae", "linear-probe"], default="supervised")
    p.add_argument(
        "--preset", default="supervised", help="minimal | moderate | balanced | extended | supervised | compact | tiny"
    )
    p.add_argument("--img-size", type=int, help="override the preset's image size")
    p.add_argument("--modalities", choices=["both", "visual", "tactile"])
    p.add_argument("--local-pe", choices=["learned", "sinusoidal", "none"])
    p.add_argument("--global-pe", choices=["learned", "sinusoidal", "none"])
    p.add_argument("--stem", choices=["nonlinear", "linear", "none", "pe_after"])
    p.add_argument("--sinusoid-scale", type=float, help="multiplies the sinusoidal PE tables (default 1)")
    add_pruning_args(p)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--weight-decay", type=float, default=0.1)
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop (and save) after this long")
    p.add_argument("--no-bf16", action="store_true", help="train in fp32 instead of bf16 autocast")
    p.add_argument(
        "--device",
        default="cpu",
        help="where the model and the batches go: cpu, cuda or cuda:N (bf16 autocast on that device); "
        "batches are still prepared and augmented on the CPU, with --threads",
    )
    p.add_argument(
        "--init",
        help="checkpoint to initialise the encoder from (linear probe, fine-tuning; "
        "a 3-channel tactile encoder is inflated to 6 channels for two sensors)",
    )
    p.add_argument(
        "--augment",
        type=float,
        default=1.0,
        help="augmentation strength (crop, flip, rotation, brightness; tactile at half); 0: none, "
        "for tasks where an object's size or a contact's extent is the signal (grasps)",
    )
    p.add_argument(
        "--tied-geometry",
        choices=["auto", "yes", "no"],
        default="auto",
        help="one crop, flip and rotation per pair for both streams (yes), or independent draws "
        "(no); auto: yes for `synth --located-touch` data, where a camera location and a "
        "tactile location correspond",
    )
    p.add_argument(
        "--twins-first",
        type=int,
        default=0,
        metavar="STEPS",
        help="a curriculum for `synth --located-touch` data: the first STEPS steps draw only the "
        "categories whose feel has a twin, where only the contact's place gives the label",
    )
    p.add_argument(
        "--tactile-sensors",
        type=int,
        choices=[0, 1, 2],
        default=0,
        help="grasp data: 2 stacks both jaws (6 channels), 1 uses jaw A only; 0: the data's own",
    )
    p.add_argument(
        "--init-blocks",
        metavar="I,J,...",
        help="which of --init's transformer blocks start the model's (default: the first ones): a "
        "shallower preset from a deeper model, e.g. 0,2,4 for minimal from a 6-block model",
    )
    p.add_argument(
        "--init-heads",
        action="store_true",
        help="fine-tuning: take the heads from --init too (where names and shapes match)",
    )
    p.add_argument(
        "--sensor-aug",
        type=float,
        default=0.0,
        metavar="P",
        help="probability per pair of a random sensor look for the tactile frame (other "
        "background and colour response; see train.sensor_augment)",
    )
    p.add_argument(
        "--tactile-reference",
        metavar="IMAGE",
        help="the training sensor's no-contact frame: tactile frames are fed as frame minus it "
        "(`no-contact-frame` writes taxim's); --sensor-aug then varies the colour response only",
    )
    p.add_argument("--sensor", help="the name of --tactile-reference's sensor (default: the data's synth.json)")
    p.add_argument("--save-every", type=int, default=200, help="steps between resumable checkpoints")
    p.add_argument(
        "--teacher",
        metavar="CHECKPOINT",
        help="knowledge distillation: this model's softened head outputs join the loss (a bundle becomes "
        "a checkpoint with `from-onnx`)",
    )
    p.add_argument("--distill-weight", type=float, default=0.5, help="the soft labels' share of the loss")
    p.add_argument("--distill-temperature", type=float, default=2.0, help="the softmax temperature of both")
    p.add_argument(
        "--distill-embedding-weight",
        type=float,
        default=0.0,
        help="with --teacher: this weight times 1 - cosine of the student's and the teacher's embeddings joins "
        "the loss (the same width needed), for a student that answers as its teacher",
    )
    p.set_defaults(func=cmd_train)


def _sensor_frame_args(values: list[str]) -> dict[str, Path]:
    frames = {}
    for value in values:
        name, sep, path = value.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--sensor-frame {value!r}: write NAME=IMAGE, e.g. gelsight_mini=mini.png")
        frames[name] = Path(path)
    return frames


def cmd_export(args: argparse.Namespace) -> int:
    from model_export.export import copy_sensor_frames, export_bundle
    from model_export.train import load_checkpoint

    model, meta = load_checkpoint(Path(args.checkpoint))
    out = Path(args.out)
    metrics = json.loads(Path(args.metrics).read_text()).get("manifest_metrics", {}) if args.metrics else {}
    card = Path(args.card).read_text() if args.card else None
    frames = copy_sensor_frames(meta, Path(args.checkpoint).parent, _sensor_frame_args(args.sensor_frame), out)
    _, report = export_bundle(
        model,
        meta,
        out,
        name=args.name or out.name,
        version=args.version,
        references_data=Path(args.references_data) if args.references_data else None,
        references_split=args.references_split,
        per_class=args.per_class,
        metrics=metrics,
        card=card,
        sensor_frames=frames,
        half_weights=args.half_weights,
    )
    if args.calib_data:
        report["quantize"] = _quantize(out, args.calib_data, args.eval_data, args.method)
    print(json.dumps(report, indent=2))
    return 0


def _quantize(bundle: Path, data: str, eval_data: str | None, method: str) -> dict[str, object]:
    from model_export.quantize import quantize_bundle

    return quantize_bundle(bundle, Path(data), Path(eval_data) if eval_data else None, method=method)


def add_quantize_options(p: argparse.ArgumentParser, data_flag: str, required: bool) -> None:
    p.add_argument(
        data_flag, required=required, help="Touch-and-Go style folder: its train split calibrates the int8 model"
    )
    p.add_argument(
        "--eval-data", help="folder whose test split measures the accuracy gate (default: the calibration folder)"
    )
    p.add_argument(
        "--method",
        choices=["nncf", "ort-static", "ort-dynamic"],
        default="nncf",
        help="nncf/ort-static: model.int8.onnx from calibration pairs, every precision re-measured; "
        "ort-dynamic: ONNX Runtime's own int8 file added beside it (no calibration), its check re-measured",
    )


def cmd_quantize(args: argparse.Namespace) -> int:
    print(json.dumps(_quantize(Path(args.bundle), args.data, args.eval_data, args.method), indent=2))
    return 0


def add_quantize(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("quantize", help="add a calibrated int8 model to a bundle and measure every precision")
    p.add_argument("--bundle", required=True)
    add_quantize_options(p, "--data", required=True)
    p.set_defaults(func=cmd_quantize)


def cmd_check_precisions(args: argparse.Namespace) -> int:
    from model_export.quantize import check_precisions, int8_files, record_checks
    from vitapes_bundle.bundle import load_bundle

    bundle = load_bundle(args.bundle)
    if args.int8_file and args.write:
        raise SystemExit("--int8-file measures a file the bundle does not hold: it cannot be written with --write")
    int8 = {"onnxruntime": Path(args.int8_file)} if args.int8_file else int8_files(bundle)
    checks = check_precisions(bundle, int8, Path(args.data), args.pairs, args.threads)

    def file_of(runtime: str, precision: str) -> str:
        return args.int8_file if args.int8_file and precision == "int8" else bundle.file_for(precision, runtime).name

    report = {
        f"{runtime} {precision}": {
            **c.model_dump(include={"pairs", "cpu", "top1_agreement", "min_cosine", "accuracy", "fp32_accuracy"}),
            "file": file_of(runtime, precision),
            "failures": c.failures(),
        }
        for (runtime, precision), c in checks.items()
    }
    if args.write:
        record_checks(Path(args.bundle), checks)
    print(json.dumps(report, indent=2))
    return 1 if any(r["failures"] for r in report.values()) else 0


def add_check_precisions(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "check-precisions",
        help="measure the bundle's precisions against ONNX Runtime fp32 on a data set (writes nothing unless --write)",
    )
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="Touch-and-Go style folder; its test split is measured")
    p.add_argument("--pairs", type=int, default=500, help="test pairs, spread over the categories")
    p.add_argument("--threads", type=int, default=0, help="engine threads (0: the runtime's default)")
    p.add_argument(
        "--write",
        action="store_true",
        help="record these checks in manifest.json `precisions` (each replaces that runtime's check of its "
        "precision; a combination that passes becomes verified): e.g. OpenVINO fp32 or bf16 measured on this CPU",
    )
    p.add_argument(
        "--int8-file",
        metavar="ONNX",
        help="a candidate int8 file to measure as ONNX Runtime's int8 instead of the bundle's files, "
        "e.g. one of bench.int8_variants' (not with --write)",
    )
    p.set_defaults(func=cmd_check_precisions)


def cmd_decode_check(args: argparse.Namespace) -> int:
    from model_export.decode_check import decode_check

    report = decode_check(
        Path(args.bundle),
        Path(args.data),
        args.pairs,
        apply=args.apply,
        decode=args.decode,
        resize=args.resize,
        others=not args.fp32_only,
    )
    print(json.dumps(report, indent=2))
    return 1 if report["failures"] else 0


def add_decode_check(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from vitapes_bundle.preprocess import DECODES, RESIZES

    p = sub.add_parser(
        "decode-check",
        help="measure a faster decoding (large JPEGs at reduced DCT scale, a "
        "bilinear resize) against the training's; --apply declares it in the manifest if it "
        "passes the accuracy gate",
    )
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="Touch-and-Go style folder; its test split is measured")
    p.add_argument("--pairs", type=int, default=500, help="test pairs, spread over the categories")
    p.add_argument("--decode", choices=DECODES, default="jpeg-dct-scaled", help="the decoding to serve")
    p.add_argument("--resize", choices=sorted(RESIZES), default="cv2.INTER_AREA", help="the resize to serve")
    p.add_argument(
        "--apply", action="store_true", help="write preprocess.decode, preprocess.resize and the check if it passes"
    )
    p.add_argument(
        "--fp32-only", action="store_true", help="the gate alone: skip reporting the other engines on the new decoding"
    )
    p.set_defaults(func=cmd_decode_check)


def add_export(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("export", help="export a checkpoint to a verified ONNX model bundle")
    p.add_argument("--checkpoint", required=True, help="final.safetensors (its .json sidecar beside it)")
    p.add_argument("--out", required=True, help="bundle folder, e.g. models/NAME")
    p.add_argument("--name", help="bundle name (default: the folder name)")
    p.add_argument("--version", default="1.0.0")
    p.add_argument("--references-data", help="labelled Touch-and-Go style folder for references.npz")
    p.add_argument("--references-split", default="test")
    p.add_argument("--per-class", type=int, default=4, help="references per category")
    p.add_argument("--metrics", help="evaluate --json output; its manifest_metrics go into the manifest")
    p.add_argument("--card", help="MODEL_CARD.md to include")
    p.add_argument(
        "--sensor-frame",
        action="append",
        default=[],
        metavar="NAME=IMAGE",
        help="a model trained on difference frames (train --tactile-reference): another sensor's "
        "no-contact frame for the bundle's sensors/ (repeatable; the training sensor's comes along)",
    )
    p.add_argument(
        "--half-weights",
        action="store_true",
        help="round the weights to float16 and store them so: half the model.onnx, computed in float32 at "
        "the same speed; the rounding changes the model slightly, so evaluate the bundle this writes",
    )
    add_quantize_options(p, "--calib-data", required=False)
    p.set_defaults(func=cmd_export)


def cmd_references(args: argparse.Namespace) -> int:
    from model_export.export import write_references
    from model_export.references import build_references, unsealed_bundle
    from vitapes_bundle.bundle import load_bundle, write_manifest

    folder = Path(args.bundle)
    manifest = json.loads((folder / "manifest.json").read_text())
    emb, ids, labels = build_references(unsealed_bundle(folder, manifest), Path(args.data), args.split, args.per_class)
    write_references(folder / "references.npz", emb, ids, labels)
    write_manifest(folder, manifest)
    load_bundle(folder)
    print(json.dumps({"bundle": str(folder), "references": len(ids)}))
    return 0


def add_references(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("references", help="rebuild a bundle's references.npz from a labelled folder")
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--per-class", type=int, default=4)
    p.set_defaults(func=cmd_references)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from model_export.evaluate import evaluate, write_report

    report = evaluate(
        Path(args.bundle),
        Path(args.data),
        Path(args.cross_data) if args.cross_data else None,
        mask_fractions=tuple(float(p) for p in args.mask_fractions.split(",")),
    )
    if args.json:
        write_report(report, Path(args.json))
    print(json.dumps(report, indent=2))
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("evaluate", help="top-1 per head, zero-shot, cross-sensor and tactile masking of a bundle")
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="folder with test.txt (queries) and train.txt (references)")
    p.add_argument("--cross-data", help="the same contacts rendered by another sensor")
    p.add_argument("--json", help="write the report here")
    p.add_argument(
        "--mask-fractions",
        default="0,0.2,0.4,0.6,0.8,1.0",
        help="comma-separated fractions of tactile patches blanked for the masking curve",
    )
    p.set_defaults(func=cmd_evaluate)


def cmd_from_onnx(args: argparse.Namespace) -> int:
    from model_export.from_onnx import checkpoint_from_bundle

    out = Path(args.out).with_suffix("")
    print(json.dumps(checkpoint_from_bundle(Path(args.bundle), out, pruning_of(args))))
    return 0


def add_from_onnx(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("from-onnx", help="rebuild a torch checkpoint from a bundle's model.onnx (to fine-tune)")
    p.add_argument("--bundle", required=True)
    p.add_argument("--out", required=True, help="checkpoint path without suffix: writes .safetensors + .json")
    add_pruning_args(p)  # the same weights with token pruning switched on (or off, 0)
    p.set_defaults(func=cmd_from_onnx)


PRUNING_FIELDS = ("tactile_keep", "attentive_keep", "attentive_from", "attentive_fuse", "merge_tokens")


def pruning_of(args: argparse.Namespace) -> dict[str, int]:
    """The token pruning and merging flags given (add_pruning_args), as config fields."""
    return {k: v for k in PRUNING_FIELDS if (v := getattr(args, k)) is not None}


def add_pruning_args(p: argparse.ArgumentParser) -> None:
    """Token pruning inside the graph, with static counts (model_export/config.py)."""
    p.add_argument(
        "--tactile-keep",
        type=int,
        metavar="K",
        help="contact-aware token pruning: only the K tactile patches of most difference-frame energy "
        "go through the stem and the blocks (0: all 196)",
    )
    p.add_argument(
        "--attentive-keep",
        type=int,
        metavar="K",
        help="pruning in later blocks (EViT): from --attentive-from on, only CLS and the K tokens CLS "
        "attends to most go on (0: none pruned)",
    )
    p.add_argument("--attentive-from", type=int, metavar="BLOCK", help="the block that prunes (default 1)")
    p.add_argument(
        "--attentive-fuse",
        action="store_true",
        default=None,
        help="with --attentive-keep: EViT's fused token, the tokens not kept go on averaged into one "
        "(weighted by CLS's attention), attended to as the tokens it stands for",
    )
    p.add_argument(
        "--merge-tokens",
        type=int,
        metavar="R",
        help="token merging (ToMe): each block averages the R tokens most similar to a partner into "
        "it, after its attention (0: none; not with --attentive-keep)",
    )


def cmd_ablate(args: argparse.Namespace) -> int:
    from model_export.ablate import Recipe, ablate, curves_table, init_energy

    recipe = Recipe(
        data=args.data,
        eval_data=args.eval_data,
        cross_data=args.cross_data,
        out=args.out,
        preset=args.preset,
        img_size=args.img_size,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        twins_first=args.twins_first,
        first_stage_data=args.first_stage_data or "",
        first_stage_steps=args.first_stage_steps,
        threads=args.threads,
        seeds=tuple(int(s) for s in args.seeds.split(",")),
    )
    if bool(recipe.first_stage_data) != (recipe.first_stage_steps > 0):
        raise SystemExit("ablate: --first-stage-data and --first-stage-steps go together")
    if args.init_energy:
        print(init_energy(recipe))
        return 0
    if args.curves:
        print(curves_table(Path(args.out)))
        return 0
    path = ablate(recipe, only=args.only.split(",") if args.only else None)
    print(path.read_text())
    return 0


def add_ablate(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("ablate", help="train, export and evaluate the paper's PE and stem ablation arms")
    p.add_argument("--data", default="data/train")
    p.add_argument("--eval-data", default="data/eval_gelsight")
    p.add_argument("--cross-data", default="data/eval_mini")
    p.add_argument("--out", default="runs/ablate", help="one folder per arm and seed, and table.md")
    p.add_argument("--preset", default="compact")
    p.add_argument("--img-size", type=int, default=96)
    p.add_argument("--steps", type=int, default=1800)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--twins-first", type=int, default=0, metavar="STEPS", help="train's --twins-first, every arm")
    p.add_argument(
        "--first-stage-data",
        metavar="DATA",
        help="a two-stage curriculum: every arm first trains --first-stage-steps on DATA without "
        "augmentation (e.g. `synth --located-layout halves-left`), then the recipe from "
        "those weights",
    )
    p.add_argument("--first-stage-steps", type=int, default=0, metavar="STEPS")
    p.add_argument("--threads", type=int, default=2, help="train's --threads (1: two ablate processes side by side)")
    p.add_argument("--seeds", default="0,1", help="comma-separated")
    p.add_argument("--only", help="comma-separated arm slugs to run (others are reported if done)")
    p.add_argument(
        "--init-energy",
        action="store_true",
        help="train nothing: print each arm's joint-sequence RMS and input-dependent energy share at initialisation",
    )
    p.add_argument(
        "--curves",
        action="store_true",
        help="train nothing: print a row per run under --out, its "
        "training-batch accuracy per stage (log.txt: the last 200 steps, the first step at 90%%) "
        "and its test category top-1 with and without touch (eval.json)",
    )
    p.set_defaults(func=cmd_ablate)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="python -m model_export", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    for add in VERBS:
        add(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:  # e.g. a pruning count the architecture cannot afford
        parser.exit(2, f"python -m model_export {args.verb}: {exc}\n")


VERBS = [
    add_synth,
    add_no_contact_frame,
    add_examples,
    add_train,
    add_export,
    add_quantize,
    add_check_precisions,
    add_decode_check,
    add_references,
    add_evaluate,
    add_from_onnx,
    add_ablate,
]

if __name__ == "__main__":
    sys.exit(main())
