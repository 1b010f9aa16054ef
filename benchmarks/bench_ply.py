"""Benchmark of the PLY reader: ingest.ply against a plyfile-based reader, speed and behaviour on damaged files.

    .venv/bin/python benchmarks/bench_ply.py [--repeats 15] [--slow-repeats 5] [--shared ../shared/data]
                                             [--baseline REV] [--write-docs docs/BENCHMARKS.md]

- Read time (median of the repeats, one process, files in the page cache) of every vertex property as float64
  columns: ``ingest.ply.read_ply_vertices`` now, the same function at git revision ``--baseline`` (the reader
  before this benchmark, when git has it), and plyfile (``PlyData.read``, its default memory-mapping of binary
  files, then the vertex columns as float64). Files: the shipped bunny sample (ASCII), a ~300k-cell cloud.ply
  written by ``write_cloud_ply`` (binary), and from ``--shared`` the real bun000 range scan (ASCII, with its
  range grid after the vertices) and the bun_zipper reference mesh (ASCII; read_ply_mesh against plyfile, both
  reading vertices and faces). Each reader's columns are checked equal to ours before timing.
- Behaviour on the fuzz corpus (tests/reliability/corpus/ply) and on damaged copies of three good files
  (truncated, wrong counts, bad headers): what our reader raises, and what plyfile raises (the error a
  plyfile-based reader would have to turn into a message naming the file and the problem). plyfile runs under
  an address-space limit: some damaged headers make it allocate what they declare.
Prints Markdown; ``--write-docs`` also puts it in that file's "PLY reader" section.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import plyfile  # type: ignore[import-untyped]
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from ingest.ply import PlyError, read_cloud_ply, read_ply_mesh, read_ply_vertices, write_cloud_ply, write_ply_mesh
from ingest.sample_data import sample_path

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## PLY reader"


def median_ms(readers: dict[str, Callable[[], object]], repeats: dict[str, int]) -> dict[str, float]:
    """Median milliseconds of ``repeats[name]`` calls of each reader, taking turns (so a change in the machine's
    load reaches all of them alike). The caller has called each once already: page cache, numpy's first calls."""
    times: dict[str, list[float]] = {name: [] for name in readers}
    for turn in range(max(repeats.values())):
        for name, read in readers.items():
            if turn < repeats[name]:
                start = time.perf_counter()
                read()
                times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(values) for name, values in times.items()}


def timed(read: Callable[[], Any]) -> tuple[Any, float]:
    start = time.perf_counter()
    result = read()
    return result, time.perf_counter() - start


def plyfile_vertices(path: Path) -> dict[str, np.ndarray]:
    """The vertex properties as float64 columns, read by plyfile."""
    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    return {name: vertex[name].astype(np.float64) for name in vertex.dtype.names}


def plyfile_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = plyfile.PlyData.read(str(path))
    vertices = np.stack([data["vertex"].data[a].astype(np.float64) for a in "xyz"], axis=1)
    return vertices, np.stack(data["face"].data["vertex_indices"]).astype(np.int64)


def reader_at(revision: str) -> ModuleType | None:
    """ingest/ply.py as it was at ``revision`` (None when git or the revision is not there)."""
    try:
        source = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{revision}:ingest/ply.py"], capture_output=True, check=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp(prefix="bench-ply-")) / "ply_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("ply_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def write_big_cloud(path: Path, n: int) -> None:
    """A cloud.ply of n cells as scanfuse writes it: a noisy 2 m x 2 m plane with ray-aligned covariances."""
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.normal(0, 0.002, n)])
    sigma = np.abs(rng.normal(1e-3, 3e-4, (n, 3)))
    covariances = np.einsum("ni,ij->nij", sigma**2, np.eye(3))
    write_cloud_ply(
        path, points, normals=np.tile([0.0, 0.0, 1.0], (n, 1)), confidence=rng.random(n),
        fidelity=rng.random(n) * 20, count=rng.integers(1, 200, n), covariances=covariances,
    )  # fmt: skip


def equal_columns(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return list(a) == list(b) and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def equal_meshes(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def speed_table(args: argparse.Namespace, folder: Path) -> list[str]:
    big = folder / "cloud.ply"
    write_big_cloud(big, args.cells)
    files: list[tuple[str, Path, str]] = [
        ("ingest/samples/bunny/bun000-every20th.ply", sample_path("bunny/bun000-every20th.ply"), "vertices"),
        (f"cloud.ply from write_cloud_ply ({args.cells:,} cells)", big, "vertices"),
    ]
    bunny = args.shared / "stanford-bunny-scans"
    if (bunny / "data" / "bun000.ply").is_file():
        files.append(("shared: bunny/data/bun000.ply (range scan)", bunny / "data" / "bun000.ply", "vertices"))
        zipper = bunny / "reconstruction" / "bun_zipper.ply"
        files.append(("shared: bunny/reconstruction/bun_zipper.ply (mesh: vertices + faces)", zipper, "mesh"))
    baseline = reader_at(args.baseline) if args.baseline else None
    head = f"scanfuse at {args.baseline} ms" if baseline else "scanfuse before ms"
    lines = [
        f"| file | format | vertices | MB | scanfuse ms | {head} | plyfile ms | plyfile / scanfuse |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for label, path, what in files:
        readers: dict[str, Callable[[], Any]]
        if what == "mesh":
            readers = {"ours": partial(read_ply_mesh, path), "plyfile": partial(plyfile_mesh, path)}
            if baseline:
                readers["before"] = partial(baseline.read_ply_mesh, path)
        else:
            readers = {"ours": partial(read_ply_vertices, path), "plyfile": partial(plyfile_vertices, path)}
            if baseline:
                readers["before"] = partial(baseline.read_ply_vertices, path)
        reference = readers["ours"]()
        repeats = {}
        for name, read in readers.items():  # each reads what ours reads; the first call is the warm-up
            result, seconds = timed(read)
            same = equal_meshes(result, reference) if what == "mesh" else equal_columns(result, reference)
            if not same:
                raise SystemExit(f"{name} reads {path} differently")
            repeats[name] = args.slow_repeats if seconds > 1.0 else args.repeats
        ms = median_ms(readers, repeats)
        data = path.read_bytes()
        fmt = data[: data.index(b"end_header")].split(b"format ", 1)[1].split()[0].decode()
        count = len(read_ply_vertices(path)["x"])
        before = f"{ms['before']:.1f}" if "before" in ms else "-"
        lines.append(
            f"| {label} | {fmt} | {count:,} | {len(data) / 1e6:.1f} | {ms['ours']:.1f} | {before} | "
            f"{ms['plyfile']:.1f} | {ms['plyfile'] / ms['ours']:.1f}x |"
        )
        print(lines[-1], file=sys.stderr, flush=True)
    return lines


def damaged_inputs(folder: Path) -> dict[str, bytes]:
    """The fuzz corpus, three good files and damaged copies of each."""
    inputs = {f"corpus/{p.name}": p.read_bytes() for p in sorted((ROOT / "tests/reliability/corpus/ply").glob("*"))}
    n = 50
    rng = np.random.default_rng(1)
    write_cloud_ply(
        folder / "small.ply", rng.normal(size=(n, 3)), normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
        confidence=rng.random(n), fidelity=rng.random(n), count=rng.integers(0, 9, n),
        covariances=np.tile(np.eye(3) * 1e-6, (n, 1, 1)),
    )  # fmt: skip
    write_ply_mesh(folder / "mesh.ply", rng.normal(size=(4, 3)), np.array([[0, 1, 2], [0, 2, 3]]))
    good = {
        "bunny sample (ascii)": sample_path("bunny/bun000-every20th.ply").read_bytes(),
        "cloud (binary)": (folder / "small.ply").read_bytes(),
        "mesh (binary)": (folder / "mesh.ply").read_bytes(),
    }
    for name, data in good.items():
        end = data.index(b"end_header")
        inputs[f"{name}"] = data
        inputs[f"{name}, cut in half"] = data[: len(data) // 2]
        inputs[f"{name}, cut in the header"] = data[:end]
        inputs[f"{name}, last byte cut"] = data[:-1]
        inputs[f"{name}, vertex count x10+"] = data.replace(b"element vertex ", b"element vertex 1", 1)
        inputs[f"{name}, vertex count 10^8 more"] = data.replace(b"element vertex ", b"element vertex 99999999", 1)
        inputs[f"{name}, no 'ply' magic"] = b"plx" + data[3:]
        inputs[f"{name}, unknown format"] = data.replace(b"format ", b"format x", 1)
        inputs[f"{name}, unknown type"] = data.replace(b"property float x", b"property flaot x", 1)
        inputs[f"{name}, no end_header"] = data.replace(b"end_header", b"end_haeder", 1)
        inputs[f"{name}, property twice"] = data.replace(b"property float y", b"property float x", 1)
    return inputs


def outcome(read: Callable[[Path], object], path: Path) -> tuple[str, str]:
    """('ok' or the exception's type, its message with the path written as <file>)."""
    try:
        read(path)
    except Exception as exc:  # the point: what each reader raises
        return type(exc).__name__, str(exc).replace(str(path), "<file>").replace("\n", " ")
    return "ok", ""


def short(text: str, width: int = 80) -> str:
    text = text.replace("|", "/")
    return text if len(text) <= width else text[: width - 1] + "…"


def behaviour_table(folder: Path) -> list[str]:
    """What the readers the commands call (read_ply_mesh for meshes, read_cloud_ply otherwise) and plyfile make
    of each damaged input."""
    inputs = damaged_inputs(folder)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = int(next(line.split()[1] for line in Path("/proc/self/status").read_text().splitlines() if "VmSize" in line))
    limit = vm * 1024 + (4 << 30)  # 4 GiB beyond what the process has mapped now
    resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    lines = ["| input | scanfuse | plyfile |", "|---|---|---|"]
    typed = named = theirs_named = only_theirs = only_ours = 0
    kinds: dict[str, int] = {}
    path = folder / "input.ply"
    for name, data in inputs.items():
        path.write_bytes(data)
        kind, message = outcome(read_ply_mesh if name.startswith("mesh") else read_cloud_ply, path)
        their_kind, their_message = outcome(plyfile.PlyData.read, path)
        typed += kind in ("ok", PlyError.__name__)
        named += kind == "ok" or message.startswith("<file>:")
        theirs_named += "<file>" in their_message
        kinds[their_kind] = kinds.get(their_kind, 0) + 1
        only_theirs += their_kind == "ok" and kind != "ok"
        only_ours += kind == "ok" and their_kind != "ok"
        ours_cell = "reads it" if kind == "ok" else f"{kind}: {short(message)}"
        theirs_cell = "reads it" if their_kind == "ok" else f"{their_kind}: {short(their_message)}"
        lines.append(f"| {name} | {ours_cell} | {theirs_cell} |")
    resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    total = len(inputs)
    summary = [
        f"{total} inputs. scanfuse: {typed} of {total} read or raise PlyError, {named} of {total} read or name the "
        f"file first. plyfile: {', '.join(f'{v} {k}' for k, v in sorted(kinds.items()))}; {theirs_named} of its "
        f"messages name the file. plyfile reads {only_theirs} input(s) that scanfuse refuses; scanfuse reads "
        f"{only_ours} that plyfile refuses. (In the corpus: scanfuse refuses NaN normals by design; it reads past "
        "damage the vertex element does not need, such as a non-ASCII comment, bytes after `ply` or a version "
        "other than 1.0, where plyfile stops.)",
        "",
    ]
    return summary + lines


def write_docs(path: Path, body: str) -> None:
    """Replace the "PLY reader" section of ``path`` (up to the next ``## `` heading), or append it."""
    text = path.read_text()
    start = text.find(SECTION)
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + body
    else:
        end = text.find("\n## ", start + len(SECTION))
        text = text[:start] + body + (text[end + 1 :] if end >= 0 else "")
    path.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15, help="reads per reader and file (median)")
    parser.add_argument("--slow-repeats", type=int, default=5, help="reads where one takes over a second")
    parser.add_argument("--cells", type=int, default=300_000)
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--baseline", default="38361df", help="git revision of the reader to compare ('' for none)")
    parser.add_argument("--write-docs", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        speed = speed_table(args, folder)
        behaviour = behaviour_table(folder)
    load = os.getloadavg()[0]
    command = (
        f"benchmarks/bench_ply.py --repeats {args.repeats} --slow-repeats {args.slow_repeats} --cells {args.cells} "
        f"--shared {args.shared}"
    )
    prose = [
        f"`{command}`, {machine()}, plyfile {_version('plyfile')}; load average {load:.1f} at the end (the "
        "cores are shared with other work: read the ratios, not the absolute times). Medians of "
        f"{args.repeats} reads ({args.slow_repeats} where one read takes over a second) of every vertex property "
        "into float64 columns (the mesh row: vertices and triangles), the readers taking turns, files in the page "
        "cache.",
    ]
    notes = [
        "The ASCII rows are where plyfile loses most: it reads every element of the file, and those with a list "
        "property (the scan's 204,800-cell range grid after its vertices, the mesh's faces) row by row in "
        "Python; ingest.ply stops after the vertex element and reads triangles with one loadtxt. Its ASCII code "
        "is the same as before: the differences between the two scanfuse columns there are the machine's noise.",
        "The binary cloud: ingest.ply now reads the body straight into a record array and converts it to float64 "
        "a block of 16,384 rows at a time (the block stays in cache for all 15 columns); the reader before "
        "converted each column in a pass over the whole body.",
        "Kept: ingest.ply's own reader. plyfile stays a dev dependency: tests/ingest/test_ply_interop.py reads "
        "every PLY scanfuse writes with it and with Open3D.",
    ]
    behaviour_intro = (
        "Behaviour on the fuzz corpus (tests/reliability/corpus/ply) and damaged copies of three good files "
        "(read_ply_mesh for the mesh, read_cloud_ply for the rest, against plyfile.PlyData.read; messages with "
        "the path written as <file>):"
    )
    wrap = textwrap.TextWrapper(width=115, break_on_hyphens=False, break_long_words=False)
    bullet = textwrap.TextWrapper(width=115, initial_indent="- ", subsequent_indent="  ", break_on_hyphens=False)
    body = "\n".join(
        [
            f"{SECTION} (issue 14) — {datetime.date.today().isoformat()}",
            "",
            *(wrap.fill(p) for p in prose),
            "",
            *speed,
            "",
            *(bullet.fill(n) for n in notes),
            "",
            wrap.fill(behaviour_intro),
            "",
            wrap.fill(behaviour[0]),
            *behaviour[1:],
            "",
        ]
    )
    print(body)
    if args.write_docs is not None:
        write_docs(args.write_docs, body)


def _version(name: str) -> str:
    from importlib.metadata import version

    return version(name)


if __name__ == "__main__":
    main()
