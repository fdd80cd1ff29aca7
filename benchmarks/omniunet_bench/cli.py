"""``omniunet-bench``: thin over :func:`bench.run_benchmark`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from omniunet_edge.cli.common import entry
from omniunet_edge.contract import DEFAULT_HEIGHT, DEFAULT_WIDTH, PRECISIONS
from omniunet_edge.errors import OmniUnetError

from .host import check_host, detect_host, host_matches
from .peers import PEERS
from .profiles import PROFILE_NAMES, BenchError, load_profile


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-bench",
        description="Benchmark an exported OmniUnet with the paper's protocol done right (warm-up excluded,"
        " synchronised), against torch eager in the same run, with a roofline projection.",
    )
    p.add_argument("--device", required=True, choices=(*PROFILE_NAMES, "auto"), help="device profile")
    p.add_argument("--mode", help="power mode of the profile (orin: 15W or 25W)")
    p.add_argument("--model", type=Path, help="exported .onnx")
    p.add_argument("--checkpoint", type=Path, help="checkpoint to export (and to load for the baseline); with"
                   " --model, the one that model was exported from, loaded for the baseline only")
    p.add_argument("--extra-modality", choices=("depth", "thermal"), help="for a max_channels=4 checkpoint")
    p.add_argument("--height", type=int, default=DEFAULT_HEIGHT)
    p.add_argument("--width", type=int, default=DEFAULT_WIDTH)
    p.add_argument("--precision", choices=PRECISIONS,
                   help="precision the model must have (default: the model's own, from its metadata)")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--baseline", choices=("torch",), help="run the exact PyTorch model eager, interleaved")
    p.add_argument("--peer", action="append", default=[], choices=sorted(PEERS), dest="peers",
                   help="also run this engine on the same file, interleaved (repeatable; optional dependency:"
                   " skipped with one line where absent)")
    p.add_argument("--control", action="store_true", help="also run the baseline against itself (fairness check)")
    p.add_argument("--pipeline", action="store_true", help="also time the whole Segmenter on raw frames")
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="rig of --pipeline's synthetic scene (default: the built-in rig of the model's size)")
    p.add_argument("--settle", type=float, default=0.2, help="idle seconds between steps (default %(default)s)")
    p.add_argument("--allow-mismatch", action="store_true", help="run a GPU profile on other hardware, labelled")
    rate = p.add_argument_group("sensor rate (instead of the paper's protocol)")
    rate.add_argument("--rate", type=float, metavar="HZ", help="offer raw frames at this rate and measure what comes out")
    rate.add_argument("--duration", type=float, default=30.0, metavar="S", help="seconds to offer frames (default %(default)s)")
    rate.add_argument("--service", type=Path, metavar="SOCKET", help="offer them to the omniunet-serve at this socket")
    p.add_argument("--json", type=Path, help="write the JSON record here")
    p.add_argument("--record", action="store_true", help="write the record under benchmarks/results/ and regenerate the table")
    return p


def resolve_model(args: argparse.Namespace) -> Path:
    if args.model:
        if args.checkpoint is not None:
            _check_exported_from(args.model, args.checkpoint)
        return args.model
    if args.checkpoint is None:
        from omniunet_edge.cli.common import default_model

        return default_model(args.height, args.width)
    from omniunet_edge.cache import checkpoint_model_path
    from omniunet_edge.contract import sha256_file
    from omniunet_export.exporter import export_onnx

    out = checkpoint_model_path(sha256_file(args.checkpoint), args.height, args.width)
    if not out.is_file():
        export_onnx(args.checkpoint, out, height=args.height, width=args.width, extra_modality=args.extra_modality)
    return out


def _check_exported_from(model: Path, checkpoint: Path) -> None:
    """Refuse a ``--checkpoint`` that ``--model`` was not exported from (its metadata records
    the checkpoint's SHA-256): the baseline would time another network."""
    from omniunet_edge.contract import ModelInfo, sha256_file
    from omniunet_edge.engines import read_metadata

    recorded = ModelInfo.from_metadata(read_metadata(model)).checkpoint_sha256
    actual = sha256_file(checkpoint)
    if recorded != actual:
        raise BenchError(f"{model} was exported from {'no checkpoint' if recorded is None else 'checkpoint ' + recorded[:12]},"
                         f" not from {checkpoint} ({actual[:12]}); the baseline would run another network")


@entry("omniunet-bench")
def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        from .bench import Options, format_table, run_benchmark, write_record
    except ImportError as exc:
        print(f"omniunet-bench: needs the bench extra (pip install '.[bench]' in the omniunet-edge checkout): {exc}", file=sys.stderr)
        return 1
    try:
        host = detect_host()
        name = args.device
        if name == "auto":
            name = next((n for n in ("orin", "rtx2070") if host_matches(load_profile(n), host)), "cpu")
        profile = load_profile(name)
        if args.iterations < 1 or args.warmup < 0:
            raise BenchError("--iterations must be >= 1 and --warmup >= 0")
        check_host(profile, host, args.allow_mismatch)  # refuse before any export or warm-up
        if args.rate is not None:
            return _rate(args, argv, host, profile)
        try:
            model = resolve_model(args)
        except ImportError as exc:
            raise BenchError(f"exporting a model needs the export extra (pip install '.[export]' in the omniunet-edge checkout),"
                             f" or pass --model FILE.onnx: {exc}") from None
        opts = Options(model=model, checkpoint=args.checkpoint, extra_modality=args.extra_modality,
                       precision=args.precision, iterations=args.iterations, warmup=args.warmup,
                       baseline=args.baseline, pipeline=args.pipeline, control=args.control,
                       settle_s=args.settle, mode=args.mode, allow_mismatch=args.allow_mismatch,
                       calibration=args.calibration, peers=tuple(args.peers), reference_row=profile.kind == "cpu")
        bar = _progress(args.warmup + args.iterations)
        try:
            record = run_benchmark(profile, host, opts, argv, progress=lambda i: bar.update(1))
        finally:
            bar.close()
    except (BenchError, OmniUnetError) as exc:
        print(f"omniunet-bench: {exc}", file=sys.stderr)
        return 1
    for peer in record.peers:
        if peer.skipped is not None:
            print(f"omniunet-bench: peer {peer.name} skipped: {peer.skipped}", file=sys.stderr)
    print(format_table(record))
    _save(args, record, write_record)
    return 0


def _save(args: argparse.Namespace, record, write) -> None:
    """``--json`` and ``--record`` (``write`` puts it under ``benchmarks/results/``) of
    either kind of record; the README's tables are regenerated from all of them."""
    if args.json:
        args.json.write_text(record.to_json())
    if args.record:
        from .table import update_readme

        from .plot import update_plot

        path = write(record)
        update_readme()
        plot = update_plot()
        print(f"recorded {path}; benchmarks/README.md tables{' and ' + plot.name if plot else ''} regenerated")


def _rate(args: argparse.Namespace, argv: list[str], host, profile) -> int:
    """``--rate``: frames at sensor rate through the Segmenter or the service."""
    import math

    from omniunet_edge.calibration import Calibration
    from omniunet_edge.sample import rig_for_model
    from omniunet_edge.segmenter import Segmenter
    from omniunet_edge.session import OWN_PROCESS_FLUSH_DENORMALS

    from .bench import ort_device
    from .rate import run_rate, write_rate_record

    if not (args.rate > 0 and math.isfinite(args.rate) and args.duration > 0 and math.isfinite(args.duration)):
        raise BenchError(f"--rate and --duration must be positive, got {args.rate:g} Hz for {args.duration:g} s")
    model = resolve_model(args)
    rig = Calibration.load(args.calibration) if args.calibration else rig_for_model(model)
    # Through the service, the local Segmenter only describes the model and supplies the rig.
    seg = Segmenter(model, device="cpu" if args.service else ort_device(profile), calibration=rig,
                    flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
    record = run_rate(seg, args.rate, args.duration, host, argv, service=args.service)
    print(record.line())
    _save(args, record, write_rate_record)
    return 0


def _progress(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="rounds", unit="round", file=sys.stderr, leave=False)


if __name__ == "__main__":
    sys.exit(main())
