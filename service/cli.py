"""The ``scanfuse`` command line. Heavy modules are imported inside each command, so --help is fast."""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Iterable, Sequence, Sized
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="scanfuse", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    figures = commands.add_parser("figures", help="write PNG reproductions of the paper's Figures 3-8 and 10")
    figures.add_argument("--out", type=Path, default=None, help="output folder (default: $SCANFUSE_OUT_DIR/figures)")
    figures.add_argument("--scale", type=float, default=None, help="global scale of Eq. 11 (default 1.5)")

    commands.add_parser("devices", help="list connected OAK devices (exit code 1 when there are none)")

    serve = commands.add_parser("serve", help="run the HTTP API (uvicorn); a default session replays the recording")
    serve.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument("--no-default-session", action="store_true", help="start with no session")
    serve.add_argument(
        "--source", nargs="+", metavar="ARG", default=None,
        help="the default session: 'recording [PATH]' (default: the shipped recording, looping) or 'oak'",
    )  # fmt: skip

    replay = commands.add_parser(
        "replay", help="fuse a whole recording or dataset folder; write cloud.ply, regions.json, summary.json"
    )
    replay.add_argument("source", type=Path, nargs="?", default=None, help="recording or dataset (default: shipped)")
    replay.add_argument("--out", type=Path, default=None, help="output folder (default: $SCANFUSE_OUT_DIR/replay)")
    replay.add_argument("--voxel", type=float, default=None, help="cell size in metres (default 0.01)")
    replay.add_argument("--no-fidelity", action="store_true", help="weight every observation equally")
    replay.add_argument("--frames", type=int, default=None, help="stop after this many frames")

    merge = commands.add_parser("merge", help="merge scans into one confidence-weighted cloud (Sec. 6.2)")
    merge.add_argument("scans", type=Path, nargs="+", help="recordings, dataset folders or PLY files")
    merge.add_argument("--out", type=Path, required=True, help="merged PLY to write")
    merge.add_argument("--voxel", type=float, default=None, help="cell size in metres (default 0.01)")
    merge.add_argument("--no-fidelity", action="store_true", help="merge without fidelity weights")
    merge.add_argument(
        "--sigma-mm", type=float, default=None, help="noise sigma for PLY files without covariances (isotropic)"
    )

    batch = commands.add_parser(
        "batch", help="merge scan archives and compute their maps tile by tile, on Dask or in this process"
    )
    batch_commands = batch.add_subparsers(dest="batch_command", required=True)
    batch_merge = batch_commands.add_parser(
        "merge", help="merge scans into a tiled cell store (Zarr); equals scanfuse merge of the same scans"
    )
    batch_merge.add_argument(
        "scans", type=Path, nargs="+", help="recordings, dataset folders, PLY files, or folders of recordings"
    )
    batch_merge.add_argument("--out", type=Path, required=True, help="store folder to write")
    batch_merge.add_argument("--voxel", type=float, default=None, help="cell size in metres (default 0.01)")
    batch_merge.add_argument("--no-fidelity", action="store_true", help="merge without fidelity weights")
    batch_merge.add_argument(
        "--sigma-mm", type=float, default=None, help="noise sigma for PLY files without covariances (isotropic)"
    )
    batch_merge.add_argument(
        "--tile-cells", type=int, default=None, help="tile edge in cells (default 64, SCANFUSE_BATCH__TILE_CELLS)"
    )
    batch_merge.add_argument("--overwrite", action="store_true", help="replace an existing store")
    batch_maps = batch_commands.add_parser(
        "maps", help="per-cell fits and likelihood/confidence volumes of a store, tile by tile (Zarr)"
    )
    batch_maps.add_argument("store", type=Path, help="store folder written by scanfuse batch merge")
    batch_maps.add_argument(
        "--stride", type=int, default=None, help="volumes sample every stride-th cell centre (default 2)"
    )
    for command in (batch_merge, batch_maps):
        command.add_argument(
            "--scheduler",
            default=None,
            help="Dask scheduler address (tcp://host:8786), or local[:N] for a local cluster of N workers "
            "(default SCANFUSE_BATCH__SCHEDULER; none: the job runs in this process)",
        )

    inspect = commands.add_parser(
        "inspect", help="read a source frame by frame and report points, dropped pixels and noise sigmas"
    )
    inspect.add_argument(
        "--source", default=None, help="oak, recording, dataset or synthetic ($SCANFUSE_INGEST__SOURCE)"
    )
    inspect.add_argument(
        "--path", type=Path, default=None, help="recording or dataset (default: the shipped recording)"
    )
    inspect.add_argument("--frames", type=int, default=None, help="stop after this many frames")

    resample = commands.add_parser(
        "resample", help="re-sample a 3D cloud where the confidence says (Sec. 6.1): fewer or more points"
    )
    resample.add_argument("input", type=Path, help="PLY cloud to read (x y z; other properties kept where known)")
    resample.add_argument("output", type=Path, help="PLY cloud to write (scanfuse's cloud layout)")
    resample.add_argument("--target", type=int, default=None, help="points to end with (below or above the input's)")
    resample.add_argument(
        "--max-variation", type=float, default=None,
        help="error bound on the surface variation lambda_i in (0, 1/3]: remove while no lambda_i rises above it "
        "(or, with --up, insert until none is above it)",
    )  # fmt: skip
    resample.add_argument("--up", action="store_true", help="with --max-variation alone: insert instead of remove")
    resample.add_argument("--scale", type=float, default=1.5, help="global scale of Eq. 11 (default 1.5)")

    reconstruct = commands.add_parser(
        "reconstruct", help="watertight triangle mesh from a 3D cloud by geodesic active contours (Sec. 6.3)"
    )
    reconstruct.add_argument("input", type=Path, help="PLY cloud to read (x y z)")
    reconstruct.add_argument("output", type=Path, help="PLY mesh to write (vertices and triangles)")
    reconstruct.add_argument("--resolution", type=int, default=128, help="grid cells along the longest side")
    reconstruct.add_argument("--scale", type=float, default=1.5, help="kernel width in voxels (Eq. 11, default 1.5)")
    reconstruct.add_argument("--iterations", type=int, default=300, help="at most this many level-set steps")

    record = commands.add_parser("record", help="record depth from a connected OAK with DepthAI's RecordMessage")
    record.add_argument("--out", type=Path, required=True, help="recording folder to create")
    record.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    record.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default 10)")
    record.add_argument("--device", default=None, help="device id or IP (default: the first one found)")

    convert = commands.add_parser(
        "convert", help="convert a dataset folder (7-Scenes, TUM RGB-D) into a DepthAI recording"
    )
    convert.add_argument("dataset", type=Path, help="dataset folder")
    convert.add_argument("out", type=Path, help="recording folder to create, or a path ending in .tar")
    convert.add_argument("--layout", default=None, help="seven_scenes or tum (default: detected)")
    convert.add_argument("--every", type=int, default=1, help="keep every n-th frame")
    convert.add_argument("--limit", type=int, default=None, help="at most this many frames")
    convert.add_argument("--provenance", default=None, help="text stored in the manifest (source, licence)")
    convert.add_argument("--overwrite", action="store_true", help="replace an existing recording")

    args = parser.parse_args(argv)
    if args.command == "figures":
        return _figures(args)
    if args.command == "devices":
        return _devices()
    if args.command == "inspect":
        return _inspect(args)
    if args.command == "serve":
        return _serve(args)
    if args.command == "replay":
        return _replay(args)
    if args.command == "merge":
        return _merge(args)
    if args.command == "batch":
        return _batch(args)
    if args.command == "resample":
        return _resample(args)
    if args.command == "reconstruct":
        return _reconstruct(args)
    if args.command == "record":
        return _record(args)
    if args.command == "convert":
        return _convert(args)
    parser.error(f"unknown command {args.command!r}")
    return 2


def _figures(args: argparse.Namespace) -> int:
    from service.figures import write_all
    from service.settings import Settings, analysis_options

    settings = Settings()
    out = args.out if args.out is not None else settings.out_dir / "figures"
    scale = 1.5 if args.scale is None else args.scale
    if not scale > 0:
        sys.stderr.write(f"scanfuse figures: --scale must be positive, got {scale}\n")
        return 2
    start = time.perf_counter()
    sys.stdout.write(f"scanfuse figures: writing 7 figures into {out}/\n")

    def report(path: str) -> None:
        sys.stdout.write(f"  wrote {path}\n")

    try:
        paths = write_all(out, scale=scale, progress=report, **analysis_options(settings))
    except OSError as exc:
        sys.stderr.write(f"scanfuse figures: cannot write into {out}: {exc}\n")
        return 1
    sys.stdout.write(f"done: {len(paths)} images in {out.resolve()} ({time.perf_counter() - start:.1f} s)\n")
    return 0


def _devices() -> int:
    from ingest.errors import DeviceError
    from ingest.sources.oak import list_devices

    try:
        devices = list_devices()
    except DeviceError as exc:
        sys.stderr.write(f"scanfuse devices: {exc}\n")
        return 1
    if not devices:
        sys.stderr.write("scanfuse devices: no OAK device found (USB or network). Connect one and try again.\n")
        return 1
    for device in devices:
        sys.stdout.write(f"{device.device_id}  {device.name}  {device.platform}  {device.state}\n")
    return 0


def _record(args: argparse.Namespace) -> int:
    from ingest.errors import DeviceError
    from ingest.sources.oak import StereoSettings, record_from_device

    seconds = 10.0 if args.seconds is None and args.frames is None else args.seconds
    try:
        seen = record_from_device(
            str(args.out), settings=StereoSettings(), frames=args.frames, duration_s=seconds, device_id=args.device
        )
    except DeviceError as exc:
        sys.stderr.write(f"scanfuse record: {exc}\n")
        return 1
    sys.stdout.write(f"recorded {seen} depth frames into {args.out.resolve()}\n")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from ingest.errors import IngestError
    from ingest.recording import convert_dataset

    def report(count: int) -> None:
        if count % 10 == 0:
            sys.stdout.write(f"  {count} frames\n")
            sys.stdout.flush()

    start = time.perf_counter()
    sys.stdout.write(f"scanfuse convert: {args.dataset} -> {args.out}\n")
    try:
        count = convert_dataset(
            args.dataset,
            args.out,
            layout=args.layout,
            every=args.every,
            limit=args.limit,
            provenance=args.provenance,
            overwrite=args.overwrite,
            progress=report,
        )
    except (IngestError, ValueError) as exc:
        sys.stderr.write(f"scanfuse convert: {exc}\n")
        return 1
    sys.stdout.write(f"done: {count} frames in {args.out.resolve()} ({time.perf_counter() - start:.1f} s)\n")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    import numpy as np

    from ingest import IngestError, frame_to_points, open_source
    from service.settings import Settings, points_options, source_options

    settings = Settings()
    overrides = {k: v for k, v in (("source", args.source), ("path", args.path)) if v is not None}
    if overrides:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update=overrides)})
    try:
        kind, options = source_options(settings)
        point_options = points_options(settings)
        frames = open_source(kind, **options)
        sys.stdout.write(f"scanfuse inspect: {kind} {options.get('path', '')}\n")
        sys.stdout.write("   seq     time s   points  dropped  largest sigma mm: median, max  smallest: median\n")
        count = 0
        total_points = 0
        for frame in frames:
            cloud = frame_to_points(frame, **point_options)
            if len(cloud):
                sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(cloud.covariances), 0.0)) * 1e3
                sigmas = f"{np.median(sigma[:, 2]):9.2f} {sigma[:, 2].max():8.2f}  {np.median(sigma[:, 0]):9.3f}"
            else:
                sigmas = f"{'-':>9} {'-':>8}  {'-':>9}"
            sys.stdout.write(
                f"{cloud.seq:6d} {cloud.timestamp:10.3f} {len(cloud):8d} {cloud.dropped.total:8d}  {sigmas}\n"
            )
            count += 1
            total_points += len(cloud)
            if args.frames is not None and count >= args.frames:
                break
    except (IngestError, ValueError) as exc:
        sys.stderr.write(f"scanfuse inspect: {exc}\n")
        return 1
    sys.stdout.write(f"done: {count} frames, {total_points} points\n")
    return 0


class _Progress:
    """A one-line progress bar on stderr (a plain line per 10 frames when stderr is not a terminal)."""

    def __init__(self, total: int | None, label: str) -> None:
        self.total = total
        self.label = label
        self.done = 0
        self.rejected = 0
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def step(self, accepted: bool) -> None:
        self.done += 1
        self.rejected += 0 if accepted else 1
        rate = self.done / max(time.perf_counter() - self.start, 1e-9)
        total = f"/{self.total}" if self.total else ""
        bar = ""
        if self.total:
            filled = int(30 * self.done / self.total)
            bar = "[" + "#" * filled + "." * (30 - filled) + "] "
        line = f"{self.label} {bar}{self.done}{total} frames, {self.rejected} rejected, {rate:.1f} frames/s"
        if self.tty:
            sys.stderr.write("\r" + line)
        elif self.done % 10 == 0 or self.done == self.total:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def _replay(args: argparse.Namespace) -> int:
    import json

    from fusion.regions import low_confidence_regions
    from ingest import Frame, IngestError, open_source
    from ingest.ply import write_snapshot_ply
    from ingest.recording import is_recording
    from ingest.sample_data import DEFAULT_RECORDING, sample_path
    from service.outputs import cloud_summary, region_to_dict
    from service.pipeline import ScanSession, replay
    from service.settings import Settings, points_options

    settings = Settings()
    source = args.source if args.source is not None else sample_path(DEFAULT_RECORDING)
    out = args.out if args.out is not None else settings.out_dir / "replay"
    voxel = args.voxel if args.voxel is not None else settings.fusion.voxel_size_m
    if not voxel > 0:
        sys.stderr.write(f"scanfuse replay: --voxel must be positive, got {voxel}\n")
        return 2
    start = time.perf_counter()
    try:
        kind = "recording" if (source.is_file() or is_recording(source)) else "dataset"
        frames: Iterable[Frame] = open_source(kind, path=source)
        total = len(frames) if isinstance(frames, Sized) else getattr(frames, "frame_count", None)
        if args.frames is not None:
            frames = itertools.islice(frames, args.frames)
            total = min(total, args.frames) if total else args.frames
        fidelity = settings.fusion.fidelity and not args.no_fidelity
        session = ScanSession(voxel_size=voxel, fidelity=fidelity, points_options=points_options(settings))
        progress = _Progress(total, "scanfuse replay")
        sys.stdout.write(f"scanfuse replay: {kind} {source} -> {out}/ ({voxel * 100:g} cm cells)\n")
        summary = replay(frames, session, progress=lambda outcome: progress.step(outcome.accepted))
        progress.close()
    except (IngestError, ValueError) as exc:
        sys.stderr.write(f"\nscanfuse replay: {exc}\n")
        return 1
    snapshot = session.snapshot()
    regions = low_confidence_regions(snapshot, **settings.regions.model_dump())
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_snapshot_ply(out / "cloud.ply", snapshot)
        (out / "regions.json").write_text(json.dumps([region_to_dict(r) for r in regions], indent=2) + "\n")
        result = {
            "source": str(source),
            "frames": summary.frames,
            "frames_rejected": summary.frames_rejected,
            "rejected": [{"seq": r.seq, "reason": r.reason} for r in summary.rejected],
            "points": summary.points,
            **cloud_summary(snapshot),
            "regions": len(regions),
            "seconds": round(time.perf_counter() - start, 3),
        }
        (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    except OSError as exc:
        sys.stderr.write(f"scanfuse replay: cannot write into {out}: {exc}\n")
        return 1
    sys.stdout.write(
        f"done: {summary.frames} frames ({summary.frames_rejected} rejected), {len(snapshot)} fused points, "
        f"mean confidence {result['mean_confidence']}, {len(regions)} low-confidence regions, "
        f"{result['seconds']:.1f} s -> {out.resolve()}\n"
    )
    return 0


def _merge(args: argparse.Namespace) -> int:
    from fusion.reconstruction import fuse_scans
    from ingest import IngestError
    from ingest.ply import write_snapshot_ply
    from service.applications import load_scan
    from service.settings import Settings

    settings = Settings()
    voxel = args.voxel if args.voxel is not None else settings.fusion.voxel_size_m
    start = time.perf_counter()
    scans = []
    try:
        for number, path in enumerate(args.scans, start=1):
            sys.stdout.write(f"  [{number}/{len(args.scans)}] {path}\n")
            sys.stdout.flush()
            scans.append(load_scan(path, voxel=voxel, sigma_mm=args.sigma_mm))
        snapshot = fuse_scans(scans, voxel_size=voxel, fidelity=not args.no_fidelity)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_snapshot_ply(args.out, snapshot)
    except (IngestError, ValueError) as exc:
        sys.stderr.write(f"scanfuse merge: {exc}\n")
        return 1
    except OSError as exc:
        sys.stderr.write(f"scanfuse merge: cannot write {args.out}: {exc}\n")
        return 1
    weighting = "without fidelity weights" if args.no_fidelity else "with fidelity weights"
    sys.stdout.write(
        f"done: {len(scans)} scans -> {len(snapshot)} fused points {weighting} in {args.out.resolve()} "
        f"({time.perf_counter() - start:.1f} s)\n"
    )
    return 0


def _batch(args: argparse.Namespace) -> int:
    from service.batch import BatchError, batch_maps, batch_merge, iter_sources, open_executor
    from service.settings import Settings

    name = f"scanfuse batch {args.batch_command}"
    settings = Settings()
    scheduler = args.scheduler if args.scheduler is not None else settings.batch.scheduler
    bar = _Stages(name)
    try:
        with open_executor(scheduler) as executor:
            where = "in this process" if scheduler is None else f"on Dask ({scheduler})"
            sys.stdout.write(f"{name}: running {where}\n")
            if executor.dashboard_link:
                sys.stdout.write(f"{name}: Dask dashboard at {executor.dashboard_link}\n")
            sys.stdout.flush()
            if args.batch_command == "merge":
                voxel = args.voxel if args.voxel is not None else settings.fusion.voxel_size_m
                tile_cells = args.tile_cells if args.tile_cells is not None else settings.batch.tile_cells
                merged = batch_merge(
                    iter_sources(args.scans), args.out, executor=executor, voxel_size=voxel,
                    fidelity=not args.no_fidelity, sigma_mm=args.sigma_mm, tile_cells=tile_cells,
                    overwrite=args.overwrite, progress=bar,
                )  # fmt: skip
                bar.close()
                sys.stdout.write(
                    f"done: {merged.scans} scans -> {merged.cells} cells ({merged.observations} observations) in "
                    f"{merged.tiles} tiles, {merged.seconds:.1f} s -> {merged.out.resolve()}\n"
                )
            else:
                stride = args.stride if args.stride is not None else settings.batch.stride
                maps = batch_maps(args.store, executor=executor, stride=stride, progress=bar)
                bar.close()
                sys.stdout.write(
                    f"done: fits of {maps.cells} cells and {maps.samples} map samples in {maps.tiles} tiles, "
                    f"{maps.seconds:.1f} s -> {maps.out.resolve()}\n"
                )
    except (BatchError, OSError) as exc:
        bar.close()
        sys.stderr.write(f"{name}: {exc}\n")
        return 1
    return 0


class _Stages:
    """Progress of a batch job's stages on stderr: a bar rewritten on a terminal, else a line per 10%."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self.shown: tuple[str, int] = ("", -1)
        self.open = False

    def __call__(self, stage: str, done: int, total: int) -> None:
        percent = 100 if total == 0 else int(100 * done / total)
        step = percent if self.tty else percent // 10 * 10
        if (stage, step) == self.shown or (stage == self.shown[0] and step < self.shown[1]):
            return
        if self.tty and self.open and stage != self.shown[0]:
            sys.stderr.write("\n")
        self.shown = (stage, step)
        filled = 30 * percent // 100
        line = (
            f"{self.label} {stage:>5} [{'#' * filled}{'.' * (30 - filled)}] {done}/{total} "
            f"({time.perf_counter() - self.start:.1f} s)"
        )
        sys.stderr.write(("\r" + line) if self.tty else line + "\n")
        sys.stderr.flush()
        self.open = True

    def close(self) -> None:
        if self.tty and self.open:
            sys.stderr.write("\n")
        self.open = False


class _Fraction:
    """Progress of one long computation on stderr: a rewritten line on a terminal, else a line per 10%."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.start = time.perf_counter()
        self.shown = -1
        self.tty = sys.stderr.isatty()

    def __call__(self, fraction: float) -> None:
        percent = int(100 * min(max(fraction, 0.0), 1.0))
        step = percent if self.tty else percent // 10 * 10
        if step <= self.shown:
            return
        self.shown = step
        line = f"{self.label}: {step:3d}% ({time.perf_counter() - self.start:.1f} s)"
        sys.stderr.write(("\r" + line) if self.tty else line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty and self.shown >= 0:
            sys.stderr.write("\n")


def _resample(args: argparse.Namespace) -> int:
    import fusion
    from ingest import IngestError
    from ingest.ply import read_cloud_ply
    from service.applications import resample_cloud, write_resampled_cloud

    name = "scanfuse resample"
    if args.target is None and args.max_variation is None:
        sys.stderr.write(f"{name}: give --target N (points to end with) or --max-variation\n")
        return 2
    if args.target is not None and args.target < 1:
        sys.stderr.write(f"{name}: --target must be a positive number of points, got {args.target}\n")
        return 2
    if args.max_variation is not None and not 0 < args.max_variation <= 1 / 3:
        sys.stderr.write(f"{name}: --max-variation must lie in (0, 1/3], got {args.max_variation}\n")
        return 2
    if not args.scale > 0:
        sys.stderr.write(f"{name}: --scale must be positive, got {args.scale}\n")
        return 2
    start = time.perf_counter()
    try:
        cloud = read_cloud_ply(args.input)
    except IngestError as exc:
        sys.stderr.write(f"{name}: {exc}\n")
        return 1
    count = len(cloud)
    sys.stdout.write(f"{name}: {args.input} ({count} points) -> {args.output}\n")
    progress = _Fraction(name)
    try:
        result = resample_cloud(
            cloud.points, target=args.target, max_variation=args.max_variation, up=args.up, scale=args.scale,
            progress=progress,
        )  # fmt: skip
        if result is None:  # the target is the input's count
            result_points, fits = cloud.points, fusion.analyze(cloud.points, scale=args.scale)
        else:
            result_points, fits = result.points, result.fits
    except ValueError as exc:
        progress.close()
        sys.stderr.write(f"{name}: {args.input}: {exc}\n")
        return 1
    progress.close()
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        write_resampled_cloud(
            args.output,
            source_points=cloud.points,
            covariances=cloud.covariances,
            fidelity=cloud.fidelity,
            count=cloud.count,
            points=result_points,
            fits=fits,
            comment=f"scanfuse resample of {args.input.name}: confidence = 1 - 3 lambda_i of the re-sampled cloud",
        )
    except OSError as exc:
        sys.stderr.write(f"{name}: cannot write {args.output}: {exc}\n")
        return 1
    sys.stdout.write(
        f"done: {count} -> {len(result_points)} points, largest lambda {float(fits.variation.max()):.4f}, "
        f"{time.perf_counter() - start:.1f} s -> {args.output.resolve()}\n"
    )
    return 0


def _reconstruct(args: argparse.Namespace) -> int:
    from ingest import IngestError
    from ingest.ply import read_cloud_ply
    from service.applications import reconstruct_points

    name = "scanfuse reconstruct"
    if args.resolution < 8 or args.resolution > 1024:
        sys.stderr.write(f"{name}: --resolution must lie in 8..1024, got {args.resolution}\n")
        return 2
    if not args.scale > 0:
        sys.stderr.write(f"{name}: --scale must be positive, got {args.scale}\n")
        return 2
    if args.iterations < 1:
        sys.stderr.write(f"{name}: --iterations must be positive, got {args.iterations}\n")
        return 2
    start = time.perf_counter()
    try:
        cloud = read_cloud_ply(args.input)
    except IngestError as exc:
        sys.stderr.write(f"{name}: {exc}\n")
        return 1
    sys.stdout.write(f"{name}: {args.input} ({len(cloud)} points) -> {args.output}, {args.resolution} cells\n")
    progress = _Fraction(name)
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        mesh = reconstruct_points(
            cloud.points,
            args.output,
            resolution=args.resolution,
            scale=args.scale,
            iterations=args.iterations,
            progress=progress,
            comment=f"scanfuse reconstruct of {args.input.name}",
        )
    except ValueError as exc:
        sys.stderr.write(f"{name}: {args.input}: {exc}\n")
        return 1
    except OSError as exc:
        sys.stderr.write(f"{name}: cannot write {args.output}: {exc}\n")
        return 1
    finally:
        progress.close()
    sys.stdout.write(
        f"done: {mesh['vertices']} vertices, {mesh['triangles']} triangles, watertight, "
        f"{time.perf_counter() - start:.1f} s -> {args.output.resolve()}\n"
    )
    return 0


def _serve(args: argparse.Namespace) -> int:
    import ipaddress

    import uvicorn

    from service.api import create_app
    from service.settings import Settings, station_tokens

    settings = Settings()
    host = args.host or settings.server.host
    port = args.port or settings.server.port
    server_updates: dict[str, object] = {}
    if args.no_default_session:
        server_updates["default_session"] = False
    if args.source:
        kind, *rest = args.source
        if kind not in ("recording", "oak") or len(rest) > 1 or (kind == "oak" and rest):
            sys.stderr.write("scanfuse serve: --source takes 'recording [PATH]' or 'oak'\n")
            return 2
        server_updates["source"] = kind
        if rest:
            server_updates["recording"] = Path(rest[0])
    if server_updates:
        settings = settings.model_copy(update={"server": settings.server.model_copy(update=server_updates)})
    try:
        tokens = station_tokens(settings)
    except ValueError as exc:
        sys.stderr.write(f"scanfuse serve: {exc}\n")
        return 2
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not tokens and not loopback:
        sys.stderr.write(
            f"scanfuse serve: refusing to bind {host} without station tokens; set SCANFUSE_TOKENS="
            "'station=token,...' or bind 127.0.0.1\n"
        )
        return 2
    from service.deadlines import header_deadline_protocol

    uvicorn.run(
        create_app(settings),
        host=host,
        port=port,
        log_level="warning",
        http=header_deadline_protocol(settings.server.header_timeout_s),  # slowloris: headers have a deadline
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
