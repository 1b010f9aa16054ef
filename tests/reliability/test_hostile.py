"""Hostile input (issue 8): stateful schemathesis, coverage-guided fuzzing of the frame decoders, oversized
bodies, slow uploads, path traversal, and a matrix of tokens x routes. Each check adds a row to the report.

Path policy: ids (sessions, jobs) are opaque keys looked up in memory, never file names, so a traversal in
one is just an unknown id (404, or WebSocket close 4404); /view/{id} serves the same static page whatever the
id; /static/ serves only files under service/web/static (404 otherwise). Recording and dataset paths in
POST /sessions must resolve (symbolic links followed) under the shipped samples, the default recording or a
folder of SCANFUSE_SERVER__SOURCE_ROOTS: anything else is refused with 403, saying nothing about the path.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import importlib
import json
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.reliability import FULL, ROOT, Report, sized
from tests.utils.server import ALPHA, BETA, call, frame_query, png16, running_server

pytestmark = pytest.mark.timeout(1800 if FULL else 300)
GAMMA_WRONG = "gamma-token-9999"
# wrong tokens beyond ASCII: latin-1 characters, and UTF-8 sent as its bytes (http.client writes headers as latin-1)
NON_ASCII_WRONG = ("gamma-tökén-9999", "gamma-✓-token-9999".encode().decode("latin-1"))
HEADER_TIMEOUT_S, BODY_TIMEOUT_S, MAX_BODY = 2.0, 3.0, 2_000_000
FUZZ_TARGETS = ("png", "raw", "imgframe", "mcap", "ply")
CORPUS = Path(__file__).with_name("corpus")


@pytest.fixture(scope="module")
def roots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A source root holding a copy of the shipped recording and a symbolic link that escapes it."""
    root = tmp_path_factory.mktemp("roots")
    shutil.copytree(sample_path(DEFAULT_RECORDING), root / "kitchen")
    (root / "escape").symlink_to("/etc")
    return root


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, roots: Path) -> Iterator[str]:
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_SERVER__MAX_FRAME_BYTES": str(MAX_BODY),
        "SCANFUSE_SERVER__HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
        "SCANFUSE_SERVER__BODY_TIMEOUT_S": str(BODY_TIMEOUT_S),
        "SCANFUSE_SERVER__SOURCE_ROOTS": json.dumps([str(roots)]),
        "SCANFUSE_DATA_DIR": str(tmp_path_factory.mktemp("data")),
    }
    log = ROOT / "out" / "reliability" / "hostile-serve.log"  # kept after the run: a 5xx's traceback is in it
    log.parent.mkdir(parents=True, exist_ok=True)
    with running_server(log, env, "--no-default-session") as base:
        yield base


@pytest.fixture(scope="module")
def frames() -> list[Any]:
    return list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:3]


def push(server: str, session: str, frame: Any, token: str = ALPHA) -> tuple[int, Any]:
    url = f"{server}/sessions/{session}/frames?{frame_query(frame)}"
    for _ in range(100):
        status, answer = call("POST", url, token=token, body=png16(frame.depth), content_type="image/png")
        if status != 429:
            break
        time.sleep(0.1)
    return status, answer


def port_of(server: str) -> int:
    return int(urllib.parse.urlsplit(server).port or 80)


def raw_exchange(server: str, chunks: list[bytes], *, gap_s: float, limit_s: float) -> tuple[bytes, float]:
    """Send ``chunks`` with ``gap_s`` between them (stopping when the server answers or closes); what came back
    and the seconds until the connection closed."""
    start = time.monotonic()
    answer = b""
    with socket.create_connection(("127.0.0.1", port_of(server)), timeout=limit_s) as sock:
        sock.setblocking(False)
        for chunk in chunks:
            try:
                sock.sendall(chunk)
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                break
            deadline = time.monotonic() + gap_s
            closed = False
            while time.monotonic() < deadline:
                try:
                    data = sock.recv(65536)
                except BlockingIOError:
                    time.sleep(0.02)
                    continue
                except ConnectionResetError:
                    closed = True
                    break
                if not data:
                    closed = True
                    break
                answer += data
            if closed:
                return answer, time.monotonic() - start
            if time.monotonic() - start > limit_s:
                break
        sock.setblocking(True)
        sock.settimeout(max(0.1, limit_s - (time.monotonic() - start)))
        try:
            while data := sock.recv(65536):
                answer += data
        except (TimeoutError, ConnectionResetError):
            pass
    return answer, time.monotonic() - start


# --- 1. stateful schemathesis ---------------------------------------------------------------------------------


def test_stateful_schemathesis_finds_no_server_error(server: str, frames: list[Any], report: Report) -> None:
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, Phase, settings
    from hypothesis.errors import Flaky
    from schemathesis.checks import not_a_server_error

    schema = schemathesis.openapi.from_url(f"{server}/openapi.json")
    body = png16(frames[0].depth)
    K = frames[0].K
    intrinsics = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
    statuses: dict[str, dict[int, int]] = {}
    created: set[str] = set()
    jobs: set[str] = set()
    on_created = {"calls": 0, "found": 0, "frame_pushes": 0, "real_frames": 0, "accepted_frames": 0}
    errors: list[str] = []

    class Hostile(schema.as_state_machine()):  # type: ignore[misc]
        def get_call_kwargs(self, case: Any) -> dict[str, Any]:
            return {"headers": {"Authorization": f"Bearer {ALPHA}"}, "timeout": 60}

        def before_call(self, case: Any) -> None:
            session = (case.path_parameters or {}).get("session_id")
            if case.operation.path.endswith("/frames") and session in created:
                on_created["frame_pushes"] += 1
                if on_created["frame_pushes"] % 2 == 1:  # every other push to a live session: a real frame
                    case.body, case.media_type = body, "image/png"
                    case.query = {**(case.query or {}), **intrinsics}
                    on_created["real_frames"] += 1

        def after_call(self, response: Any, case: Any) -> None:
            super().after_call(response, case)
            label = f"{case.operation.method.upper()} {case.operation.path}"
            statuses.setdefault(label, {}).setdefault(response.status_code, 0)
            statuses[label][response.status_code] += 1
            if response.status_code >= 500:
                errors.append(f"{label} -> {response.status_code}: {response.text[:300]}")
            if label == "POST /sessions" and response.status_code == 201:
                created.add(response.json()["id"])
            if response.status_code == 202 and "job" in response.text[:200]:
                jobs.add(str(response.json().get("id")))
            session = (case.path_parameters or {}).get("session_id")
            if session in created:
                on_created["calls"] += 1
                on_created["found"] += response.status_code != 404
                if label.endswith("/frames") and response.status_code == 202:
                    on_created["accepted_frames"] += 1

        def validate_response(self, response: Any, case: Any, additional_checks: Any = None, **kwargs: Any) -> None:
            case.validate_response(response, checks=[not_a_server_error])

        def teardown(self) -> None:  # no background work outlives a scenario (synthetic sources, jobs)
            for job in list(jobs):
                call("DELETE", f"{server}/jobs/{job}", token=ALPHA)
            for session in list(created):
                call("DELETE", f"{server}/sessions/{session}", token=ALPHA)

    operations = [result.ok() for result in schema.get_all_operations()]
    labels = {f"{op.method.upper()} {op.path}" for op in operations}
    linked = {label for label in labels if "{" in label} | {"POST /sessions"}
    # Runs of a few scenarios each until the time is spent (full) or every operation was reached; the server's
    # state makes Hypothesis' replays inconsistent now and then (Flaky), which ends a run, not the test.
    start = time.monotonic()
    runs = flaky = 0
    while True:
        runs += 1
        try:
            Hostile.run(
                settings=settings(
                    max_examples=sized(40, 10),
                    stateful_step_count=sized(15, 8),
                    phases=[Phase.generate],
                    deadline=None,
                    suppress_health_check=list(HealthCheck),
                    database=None,
                )
            )
        except Flaky:
            flaky += 1
        elapsed = time.monotonic() - start
        calls = sum(sum(by_status.values()) for by_status in statuses.values())
        enough = linked <= set(statuses) and calls >= 500
        if elapsed > sized(300, 120) or (not FULL and enough):
            break
    # which operations a scenario draws is random (two clean-clone CI runs drew only pushes to unknown sessions),
    # so generated pushes to a live session are made sure of here, not left to the draw
    live_frame_pass(server, schema, statuses, errors, on_created, body=body, intrinsics=intrinsics)
    # operations no link leads to (/health, /metrics, /sources): a stateless pass, so every operation is hit
    for operation in operations:
        if f"{operation.method.upper()} {operation.path}" not in statuses:
            stateless_pass(operation, statuses, errors)
    for job in call("GET", f"{server}/jobs", token=ALPHA)[1]:
        call("DELETE", f"{server}/jobs/{job['id']}", token=ALPHA)
    for session in call("GET", f"{server}/sessions", token=ALPHA)[1]:
        call("DELETE", f"{server}/sessions/{session['id']}", token=ALPHA)
    calls = sum(sum(by_status.values()) for by_status in statuses.values())
    reached = labels & set(statuses)
    assert not errors, "\n".join(errors[:10])
    assert len(reached) == len(operations), sorted({f"{op.method.upper()} {op.path}" for op in operations} - reached)
    assert len(created) >= 3 and on_created["found"] >= 10, (len(created), on_created)
    # the frame route of a live session got real frames among the generated ones: the plain one was accepted,
    # those with generated query fields were accepted or refused, never a 5xx (checked above)
    assert on_created["real_frames"] >= 2 and on_created["accepted_frames"] >= 1, (
        on_created,
        statuses.get("POST /sessions/{session_id}/frames"),
    )
    report.add(
        "hostile input",
        "schemathesis stateful (POST /sessions -> every /sessions/{id}/..., job links; a stateless pass for the "
        "unlinked /health, /metrics, /sources)",
        amount=f"{calls} requests over {len(operations)} operations in {elapsed:.0f} s ({runs} runs); "
        f"{len(created)} sessions "
        f"created, {on_created['calls']} calls on them ({on_created['found']} found), "
        f"{on_created['real_frames']} real frames pushed, {on_created['accepted_frames']} accepted",
        result="no 5xx, no crash",
    )


def live_frame_pass(
    server: str,
    schema: Any,
    statuses: dict[str, dict[int, int]],
    errors: list[str],
    on_created: dict[str, int],
    *,
    body: bytes,
    intrinsics: dict[str, float],
) -> None:
    """Generated pushes to one live push session: first the real frame with its intrinsics alone (which must be
    accepted), then generated cases, every other one carrying the real frame amid generated query fields."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    if status != 201:
        errors.append(f"POST /sessions (push) -> {status}: {created}")
        return
    session = created["id"]
    operation = schema["/sessions/{session_id}/frames"]["POST"]
    label = f"{operation.method.upper()} {operation.path}"
    pushes = {"count": 0}

    def send(case: Any, *, real: bool, plain: bool = False) -> None:
        case.path_parameters = {**(case.path_parameters or {}), "session_id": session}
        if real:
            case.body, case.media_type = body, "image/png"
            case.query = dict(intrinsics) if plain else {**(case.query or {}), **intrinsics}
            on_created["real_frames"] += 1
        on_created["frame_pushes"] += 1
        response = case.call(headers={"Authorization": f"Bearer {ALPHA}"}, timeout=60)
        statuses.setdefault(label, {}).setdefault(response.status_code, 0)
        statuses[label][response.status_code] += 1
        on_created["calls"] += 1
        on_created["found"] += response.status_code != 404
        on_created["accepted_frames"] += response.status_code == 202
        if response.status_code >= 500:
            errors.append(f"{label} (live session) -> {response.status_code}: {response.text[:300]}")

    @given(data=st.data())
    @settings(max_examples=sized(40, 8), deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def exercise(data: Any) -> None:
        pushes["count"] += 1
        send(data.draw(operation.as_strategy()), real=pushes["count"] % 2 == 1, plain=pushes["count"] == 1)

    exercise()
    call("DELETE", f"{server}/sessions/{session}", token=ALPHA)


def stateless_pass(operation: Any, statuses: dict[str, dict[int, int]], errors: list[str]) -> None:
    """A few generated requests to one operation with the owner's token, their statuses and 5xx recorded."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    @given(data=st.data())
    @settings(max_examples=sized(30, 5), deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def exercise(data: Any) -> None:
        case = data.draw(operation.as_strategy())
        response = case.call(headers={"Authorization": f"Bearer {ALPHA}"}, timeout=60)
        label = f"{operation.method.upper()} {operation.path}"
        statuses.setdefault(label, {}).setdefault(response.status_code, 0)
        statuses[label][response.status_code] += 1
        if response.status_code >= 500:
            errors.append(f"{label} -> {response.status_code}: {response.text[:300]}")

    exercise()


# --- 2. coverage-guided fuzzing of the frame decoders -----------------------------------------------------


def fuzz_module(target: str) -> Any:
    return importlib.import_module(f"fuzz.fuzz_{target}")


@pytest.mark.parametrize("target", FUZZ_TARGETS)
def test_fuzzed_decoders_neither_crash_nor_hang(target: str, tmp_path: Path, report: Report) -> None:
    pytest.importorskip("atheris", reason="atheris is a dev dependency (pip install -e '.[dev]')")
    seeds = tmp_path / "seeds"
    seeds.mkdir()
    for number, data in enumerate(fuzz_module(target).seeds()):
        (seeds / f"seed-{number}").write_bytes(data)
    seconds = sized(120, 8)
    folders = [str(seeds)] + ([str(CORPUS / target)] if (CORPUS / target).is_dir() else [])
    command = [
        sys.executable, str(ROOT / "fuzz" / f"fuzz_{target}.py"), f"-max_total_time={seconds}", "-timeout=10",
        "-rss_limit_mb=3072", f"-artifact_prefix={tmp_path}/", "-print_final_stats=1", *folders,
    ]  # fmt: skip
    run = subprocess.run(command, capture_output=True, text=True, timeout=seconds + 120, cwd=ROOT)
    output = run.stdout + run.stderr
    artifacts = [p for p in tmp_path.iterdir() if p.name.startswith(("crash-", "timeout-", "oom-", "leak-"))]
    if artifacts:  # kept for a regression file under tests/reliability/corpus/<target>/
        kept = ROOT / "out" / "reliability" / f"fuzz-{target}"
        kept.mkdir(parents=True, exist_ok=True)
        for artifact in artifacts:
            shutil.copy(artifact, kept / artifact.name)
    excerpt = output[output.find("=== Uncaught Python exception") :][:3000] if artifacts else output[-3000:]
    assert run.returncode == 0 and not artifacts, ([p.name for p in artifacts], excerpt)
    executions = int(re.findall(r"stat::number_of_executed_units:\s*(\d+)", output)[-1])
    coverage = re.findall(r"cov: (\d+)", output)
    assert executions > 100
    report.add(
        "hostile input",
        f"atheris on the {target} decoder ({fuzz_module(target).__doc__.split(':')[0].split('(')[0].strip()})",
        amount=f"{executions} inputs in {seconds} s (per-input limit 10 s), seeds from ingest/samples",
        result=f"no crash, no hang; {coverage[-1] if coverage else '?'} coverage edges",
    )


def test_crashing_inputs_found_by_the_fuzzers_are_refused_cleanly(report: Report) -> None:
    """Every input the fuzzers once crashed on (tests/reliability/corpus/<target>/) now passes the harness."""
    files = sorted(p for p in CORPUS.glob("*/*") if p.is_file())
    assert {p.parent.name for p in files} == set(FUZZ_TARGETS)
    for path in files:
        fuzz_module(path.parent.name).one_input(path.read_bytes())  # warnings are errors in this suite
    report.add(
        "hostile input",
        "regression inputs the fuzzers crashed on",
        amount=f"{len(files)} files ({', '.join(sorted(p.parent.name + '/' + p.name for p in files))})",
        result="each refused with IngestError/ValueError, journals read up to the damage (were KeyError, "
        "AttributeError, IndexError, OverflowError, a ValueError out of read_journal, RuntimeWarning, UserWarning, "
        "DecompressionBombWarning)",
    )


def test_the_found_bugs_answer_422_over_http(server: str, frames: list[Any]) -> None:
    """The crashes found by the fuzzers and by schemathesis, sent as frames: a clear 422, never a 500."""
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    for timestamp in ("1e300", "-1", "-1e300", "inf", "nan"):  # schemathesis: timestamps the journal cannot store
        url = f"{server}/sessions/{created['id']}/frames?{frame_query(frames[0])}".replace(
            f"timestamp={frames[0].timestamp}", f"timestamp={timestamp}"
        )
        status, answer = call("POST", url, token=ALPHA, body=png16(frames[0].depth), content_type="image/png")
        assert status == 422 and "timestamp" in json.dumps(answer), (timestamp, answer)
    url = f"{server}/sessions/{created['id']}/frames?{frame_query(frames[0])}"
    status, answer = call(
        "POST", url.replace(f"seq={frames[0].seq}", f"seq={2**32}"), token=ALPHA, body=png16(frames[0].depth),
        content_type="image/png",
    )  # fmt: skip
    assert status == 422 and "seq" in json.dumps(answer), answer  # uint32 in the MCAP (a 500, and a broken journal)
    from ingest.frame_codecs import (
        encode_img_frame,  # an ImgFrame carries its own stamps: a negative one is refused the same
    )

    frame = fuzz_module("png").sample_frames(1)[0]
    negative = dataclasses.replace(frame, timestamp=-5.0)
    status, answer = call(
        "POST", f"{server}/sessions/{created['id']}/frames", token=ALPHA, body=encode_img_frame(negative),
        content_type="application/x-protobuf",
    )  # fmt: skip
    assert status == 422 and "timestamp" in answer["detail"], answer
    url = f"{server}/sessions/{created['id']}/frames?fx=500&fy=500&cx=10&cy=10"
    for name, content_type in [("imgframe/unknown-pixel-type", "application/x-protobuf")]:
        status, answer = call("POST", url, token=ALPHA, body=(CORPUS / name).read_bytes(), content_type=content_type)
        assert status == 422 and "unknown pixel type" in answer["detail"], answer
    status, answer = call(
        "POST", url, token=ALPHA, body=(CORPUS / "png" / "ico-decompression-bomb").read_bytes(),
        content_type="image/png",
    )  # fmt: skip
    assert status == 422 and "not an image file" in answer["detail"], answer
    status, answer = call(
        "POST", f"{server}/sessions/{created['id']}/compare", token=ALPHA,
        body={"vertices": [[0, 0, 0]] * 3, "faces": [[0, 1, 2**70]]},
    )  # fmt: skip
    assert status == 422 and "faces" in json.dumps(answer), answer  # schemathesis: int64 overflow (a 500)
    assert call("DELETE", f"{server}/sessions/{created['id']}", token=ALPHA)[0] == 204  # the journal is intact


# --- 3. oversized bodies, slow uploads, path traversal ------------------------------------------------------


def bomb_png(width: int, height: int) -> bytes:
    """A 16-bit PNG of zeros declaring width x height pixels: small on the wire, huge decoded."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\0" * (1 + 2 * width)
    stream = zlib.compressobj(9)
    data = b"".join(stream.compress(row) for _ in range(64)) + stream.flush()  # the first rows only: enough
    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


def test_oversized_bodies_are_refused(server: str, frames: list[Any], report: Report) -> None:
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    url = f"{server}/sessions/{created['id']}/frames?{frame_query(frames[0])}"
    # declared too large: refused from the Content-Length, before the body is kept
    status, answer = call("POST", url, token=ALPHA, body=b"\0" * (MAX_BODY + 1), content_type="image/png")
    assert status == 413 and f"limit of {MAX_BODY} bytes" in answer["detail"], answer
    # chunked (no Content-Length): counted as it arrives
    path = urllib.parse.urlsplit(url)
    head = (
        f"POST {path.path}?{path.query} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ALPHA}\r\n"
        "Content-Type: image/png\r\nTransfer-Encoding: chunked\r\n\r\n"
    ).encode()
    piece = b"\0" * 500_000
    chunks = [head] + [b"%x\r\n" % len(piece) + piece + b"\r\n"] * 6 + [b"0\r\n\r\n"]
    answer_raw, _ = raw_exchange(server, chunks, gap_s=0.05, limit_s=30)
    assert answer_raw.startswith(b"HTTP/1.1 413") and b"exceeds the limit" in answer_raw, answer_raw[:300]
    # a JSON body too large for any route
    status, answer = call(
        "POST", f"{server}/sessions/{created['id']}/compare", token=ALPHA,
        body={"vertices": [[0.0, 0.0, 0.0]] * 120_000, "weights": [1.0] * 120_000},
    )  # fmt: skip
    assert status == 413, answer
    # a decompression bomb below Pillow's own limit: 5000 x 5000 16-bit pixels (50 MB decoded) in a few KB
    bomb = bomb_png(5000, 5000)
    assert len(bomb) < 50_000
    started = time.monotonic()
    status, answer = call("POST", url, token=ALPHA, body=bomb, content_type="image/png")
    assert status == 422 and "larger than a depth frame may be" in answer["detail"], answer
    bomb_s = time.monotonic() - started
    # headers over 16 KiB, sent whole (h11 alone only bounds headers that arrive in pieces)
    answer_raw, _ = raw_exchange(
        server, [b"GET /health HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 100_000 + b"\r\n\r\n"], gap_s=2, limit_s=10
    )
    assert answer_raw.startswith(b"HTTP/1.1 431") and b"headers exceed 16384 bytes" in answer_raw, answer_raw[:200]
    assert call("GET", f"{server}/health")[0] == 200
    report.add(
        "hostile input",
        "oversized bodies: declared, chunked, JSON, decompression-bomb PNG, 100 KB header",
        amount=f"5 requests against a {MAX_BODY // 1000} KB limit",
        result=f"413, 413, 413, 422 in {bomb_s * 1e3:.0f} ms (5000x5000 refused before decoding), 431",
    )


def timed_call(*args: Any, **kwargs: Any) -> tuple[int, Any, float]:
    """:func:`call`, and how long it took (seconds)."""
    started = time.perf_counter()
    status, answer = call(*args, **kwargs)
    return status, answer, time.perf_counter() - started


def test_an_unauthenticated_large_body_costs_milliseconds(server: str, report: Report) -> None:
    """The token is checked from the headers, before any body is read (issue 15, item 2): a body as large as a
    route takes, sent without a token, with a wrong one or a non-ASCII one, is refused with 401 in milliseconds,
    whereas the owner's same body is parsed (what an unauthenticated one would cost if it were parsed first)."""
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201, created
    compare = f"{server}/sessions/{created['id']}/compare"
    n = 26_000  # ~0.96 MB of JSON: under the 1 MiB JSON limit, so the owner's copy is parsed
    body = json.dumps({"vertices": [[0.123456, 0.123456, 0.123456]] * n, "weights": [1.0] * (n - 1)}).encode()
    assert 0.8e6 < len(body) < 2**20
    call("GET", f"{server}/health")  # warm
    refused: list[float] = []
    for token in (None, GAMMA_WRONG, *NON_ASCII_WRONG):
        status, answer, seconds = timed_call("POST", compare, token=token, body=body, content_type="application/json")
        assert status == 401, (token, status, answer)
        refused.append(seconds)
    frame = b"\x89PNG" + b"\0" * (MAX_BODY - 100_000)  # a frame body just under the frame limit
    status, _, frame_s = timed_call(
        "POST", f"{server}/sessions/{created['id']}/frames", body=frame, content_type="image/png"
    )
    assert status == 401
    huge = b"[" + b"0.123456," * 1_700_000 + b"0]"  # 15 MB, the repro: beyond every limit
    head = (
        f"POST {urllib.parse.urlsplit(compare).path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(huge)}\r\n\r\n"
    ).encode()  # sent raw: the server answers from the headers and closes, which urllib reports as a reset
    pieces = [huge[i : i + 2**20] for i in range(0, len(huge), 2**20)]
    huge_answer, huge_s = raw_exchange(server, [head, *pieces], gap_s=0.002, limit_s=10)
    huge_status = int(huge_answer.split(b" ", 2)[1]) if huge_answer.startswith(b"HTTP/1.1 ") else 0
    assert huge_status in (401, 413), huge_answer[:200]
    # four at once, and /health meanwhile
    with concurrent.futures.ThreadPoolExecutor(5) as pool:
        burst = [pool.submit(timed_call, "POST", compare, body=body, content_type="application/json") for _ in range(4)]
        health = pool.submit(timed_call, "GET", f"{server}/health")
        burst_answers = [f.result() for f in burst]
        health_status, _, health_s = health.result()
    assert [a[0] for a in burst_answers] == [401] * 4 and health_status == 200
    status, answer, parsed_s = timed_call("POST", compare, token=ALPHA, body=body, content_type="application/json")
    assert status == 422 and "weights" in answer["detail"], answer  # parsed, then refused by the route
    call("DELETE", f"{server}/sessions/{created['id']}", token=ALPHA)
    burst_s = max(a[2] for a in burst_answers)
    slowest = max([*refused, frame_s, huge_s, burst_s])
    report.add(
        "hostile input",
        "unauthenticated large bodies: what a request costs before its token is checked",
        amount=f"4 x {len(body) / 1e6:.1f} MB JSON (no token, wrong, 2 non-ASCII wrong), a {len(frame) / 1e6:.1f} MB "
        f"frame, a {len(huge) / 1e6:.0f} MB JSON, 4 x {len(body) / 1e6:.1f} MB at once",
        result=f"401 in {1e3 * min(refused):.0f}-{1e3 * max(refused):.0f} ms (JSON), {1e3 * frame_s:.0f} ms (frame), "
        f"{huge_status} in {1e3 * huge_s:.0f} ms (15 MB); 4 at once: slowest {1e3 * burst_s:.0f} ms, "
        f"/health {1e3 * health_s:.0f} ms meanwhile; the owner's same JSON parsed and refused (422) in "
        f"{1e3 * parsed_s:.0f} ms",
    )
    assert slowest < 0.25, (refused, frame_s, huge_s, burst_answers)  # parsing a 15 MB body first took ~1.8 s
    # parsed before the token check, each refusal would cost what the owner's parse costs
    assert sorted(refused)[len(refused) // 2] < parsed_s / 3, (refused, parsed_s)
    assert health_s < 0.5


def test_slow_uploads_are_cut_off(server: str, frames: list[Any], report: Report) -> None:
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    # headers trickled a byte at a time, and a connection that sends nothing
    request = f"GET /sessions HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ALPHA}\r\n\r\n".encode()
    answer, header_s = raw_exchange(server, [request[i : i + 1] for i in range(len(request))], gap_s=0.3, limit_s=20)
    assert answer.startswith(b"HTTP/1.1 408") and b"headers not received within 2 s" in answer, answer[:200]
    assert HEADER_TIMEOUT_S - 0.2 <= header_s <= HEADER_TIMEOUT_S + 2, header_s
    answer, idle_s = raw_exchange(server, [b""], gap_s=HEADER_TIMEOUT_S + 3, limit_s=20)
    assert answer.startswith(b"HTTP/1.1 408") and idle_s <= HEADER_TIMEOUT_S + 2, (answer[:100], idle_s)
    # a frame body trickled a byte at a time after prompt headers
    body = png16(frames[0].depth)
    query = frame_query(frames[0])
    head = (
        f"POST /sessions/{created['id']}/frames?{query} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ALPHA}\r\n"
        f"Content-Type: image/png\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    answer, body_s = raw_exchange(server, [head] + [body[i : i + 1] for i in range(200)], gap_s=0.25, limit_s=20)
    assert answer.startswith(b"HTTP/1.1 408") and b"did not arrive within 3 s" in answer, answer[:300]
    assert BODY_TIMEOUT_S - 0.2 <= body_s <= BODY_TIMEOUT_S + 2, body_s
    # many slowloris connections at once: all cut off, the server answers meanwhile
    count = sized(200, 40)
    sockets = [socket.create_connection(("127.0.0.1", port_of(server))) for _ in range(count)]
    try:
        for sock in sockets:
            sock.sendall(b"GET /health HTTP/1.1\r\nHo")
        started = time.monotonic()
        assert call("GET", f"{server}/health")[0] == 200
        health_s = time.monotonic() - started
        time.sleep(HEADER_TIMEOUT_S + 1.5)
        closed = 0
        for sock in sockets:
            sock.settimeout(2)
            closed += sock.recv(4096).startswith(b"HTTP/1.1 408")
    finally:
        for sock in sockets:
            sock.close()
    assert closed == count
    status, info = call("GET", f"{server}/sessions/{created['id']}", token=ALPHA)
    assert status == 200 and info["frames_received"] == 0  # the cut-off frame was not taken
    report.add(
        "hostile input",
        "slow uploads (slowloris): headers and body trickled byte by byte, idle connections, many at once",
        amount=f"3 single connections + {count} concurrent; deadlines {HEADER_TIMEOUT_S:g} s headers, "
        f"{BODY_TIMEOUT_S:g} s body (defaults 10 s, 60 s)",
        result=f"408 after {header_s:.1f} s (headers), {idle_s:.1f} s (idle), {body_s:.1f} s (body, frame not "
        f"taken); {closed}/{count} concurrent cut off, /health answered in {health_s * 1e3:.0f} ms meanwhile",
    )


TRAVERSALS = [
    "../../../../etc/passwd",
    "..%2f..%2f..%2fetc%2fpasswd",
    "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
    "..%5c..%5cwindows",
    "%252e%252e%252fetc",
    "/etc/passwd",
    "....//....//etc",
    "%00",
    "a" * 5000,
]


def test_path_traversal_in_every_name_or_path_parameter_is_refused(server: str, roots: Path, report: Report) -> None:
    tried = 0
    quoted = [urllib.parse.quote(t, safe="%") for t in TRAVERSALS]
    for name in quoted:
        for method, template in [
            ("GET", "/sessions/{}"), ("GET", "/sessions/{}/cloud"), ("POST", "/sessions/{}/stop"),
            ("DELETE", "/sessions/{}"), ("GET", "/jobs/{}"), ("GET", "/jobs/{}/result"), ("DELETE", "/jobs/{}"),
        ]:  # fmt: skip
            status, answer = call(method, f"{server}{template.format(name)}", token=ALPHA)
            tried += 1
            assert status == 404 and "root:" not in json.dumps(answer), (method, template, name, status, answer)
        status, page = call("GET", f"{server}/view/{name}")
        tried += 1
        assert status in (200, 404) and b"root:" not in (page if isinstance(page, bytes) else b"")
        if status == 200:
            assert b"/static/app.js" in page  # the same static page, whatever the id
        for static in (f"/static/{name}", f"/static/{name}/service/app.py", "/static/..%2f..%2fapp.py"):
            status, body = call("GET", f"{server}{static}")
            tried += 1
            assert status == 404 and b"create_app" not in (body if isinstance(body, bytes) else b""), static
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    for name in quoted[:4]:
        ws_url = f"{server.replace('http', 'ws')}/sessions/{name}/live?token={ALPHA}"
        try:
            with connect(ws_url, open_timeout=10) as ws:
                ws.recv(timeout=10)
                raise AssertionError(f"{name}: the WebSocket stayed open")
        except ConnectionClosed as closed:
            assert closed.rcvd is not None and closed.rcvd.code == 4404, closed
        except Exception as exc:  # a path the router itself refuses (no WebSocket route): an HTTP 404
            assert "404" in str(exc) or "403" in str(exc), exc
        tried += 1
    samples = sample_path(DEFAULT_RECORDING)
    refused_paths = [
        "/etc", "/etc/passwd", "../../../../etc", str(samples / ".." / ".." / ".." / "service"),
        str(roots / "escape"), str(roots / ".." / ".."), "~root", str(ROOT / "service"),
    ]  # fmt: skip
    for kind in ("recording", "dataset"):
        for path in refused_paths:
            status, answer = call(
                "POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": kind, "path": path}}
            )
            tried += 1
            assert status == 403 and "outside the allowed source folders" in answer["detail"], (kind, path, answer)
            assert "passwd" not in answer["detail"].replace(path, "")  # nothing about what is there
    allowed = [str(samples), str(roots / "kitchen"), str(roots / ".." / roots.name / "kitchen")]
    for path in allowed:
        status, answer = call(
            "POST", f"{server}/sessions", token=ALPHA,
            body={"source": {"kind": "recording", "path": path, "max_frames": 1}},
        )  # fmt: skip
        tried += 1
        assert status == 201, (path, answer)
        call("DELETE", f"{server}/sessions/{answer['id']}", token=ALPHA)
    report.add(
        "hostile input",
        "path traversal in session ids, job ids, /view/{id}, /static/, the WebSocket and source paths",
        amount=f"{tried} requests ({len(TRAVERSALS)} traversal forms, {len(refused_paths)} source paths x 2 kinds)",
        result="ids: 404 / close 4404; /view: the static page; /static: 404; source paths outside the allowed "
        f"folders (symlinks followed): 403; {len(allowed)} allowed paths: 201",
    )


# --- 4. tokens x routes -------------------------------------------------------------------------------------

PUBLIC = {"/health", "/", "/view/{session_id}", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}


def app_routes() -> tuple[list[tuple[str, str]], list[str], list[str]]:
    """(method, path) of every HTTP route, the WebSocket paths and the mounts, read from the app itself (its own
    routes and those of the routers it includes, ``service.api.routes.ROUTERS``)."""
    from fastapi.routing import APIRoute, APIWebSocketRoute
    from starlette.routing import Mount, Route, WebSocketRoute

    from service.api import create_app
    from service.api.routes import ROUTERS
    from service.settings import Settings

    app = create_app(Settings(data_dir=None, tokens=f"alpha={ALPHA}"))
    http: list[tuple[str, str]] = []
    sockets: list[str] = []
    mounts: list[str] = []
    for route in [*app.routes, *(route for router in ROUTERS for route in router.routes)]:
        if isinstance(route, APIRoute | Route):
            http += [(method, route.path) for method in sorted(route.methods or ()) if method != "HEAD"]
        elif isinstance(route, APIWebSocketRoute | WebSocketRoute):
            sockets.append(route.path)
        elif isinstance(route, Mount):
            mounts.append(route.path)
    return http, sockets, mounts


def valid_request(method: str, path: str, ids: dict[str, str], frame: Any) -> tuple[str, Any, str | None]:
    """(url path + query, body, content type) of a request that succeeds for the owner; KeyError for a route
    this table does not know yet (add it: every route is in the matrix)."""
    known: dict[tuple[str, str], tuple[str, Any, str | None]] = {
        ("POST", "/sessions/{session_id}/frames"): (f"?{frame_query(frame)}", png16(frame.depth), "image/png"),
        ("GET", "/sessions/{session_id}/maps/{kind}"): ("?origin=0,0,1&resolution=8", None, None),
        ("POST", "/sessions/{session_id}/maps/{kind}/query"): ("", {"points": [[0, 0, 1]]}, None),
        ("POST", "/sessions/{session_id}/resample"): ("", {"target": 10}, None),
        ("POST", "/sessions/{session_id}/compare"): ("", {"vertices": [[0, 0, 1]], "weights": [1.0]}, None),
        ("POST", "/sessions/{session_id}/reconstruct"): ("", {"resolution": 8, "iterations": 2}, None),
        ("POST", "/sessions"): ("", {"source": {"kind": "push"}}, None),
    }
    plain = {("GET", p) for p in ("/sources", "/metrics", "/sessions", "/jobs")} | {
        ("GET", "/sessions/{session_id}"), ("GET", "/sessions/{session_id}/cloud"),
        ("GET", "/sessions/{session_id}/regions"), ("GET", "/sessions/{session_id}/next_views"),
        ("POST", "/sessions/{session_id}/stop"),
        ("DELETE", "/sessions/{session_id}"), ("GET", "/jobs/{job_id}"), ("GET", "/jobs/{job_id}/result"),
        ("DELETE", "/jobs/{job_id}"),
    }  # fmt: skip
    query, body, content_type = ("", None, None) if (method, path) in plain else known[(method, path)]
    return path.format(**ids) + query, body, content_type


def test_no_station_reaches_another_stations_sessions_on_any_route(
    server: str, frames: list[Any], report: Report
) -> None:
    http, sockets, mounts = app_routes()
    assert len(http) >= 20 and mounts == ["/static"]
    assert sorted(sockets) == ["/sessions/{session_id}/ingest", "/sessions/{session_id}/live"]
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    session = created["id"]
    assert push(server, session, frames[0])[0] == 202
    deadline = time.monotonic() + 60
    while call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]["frames_integrated"] < 1:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    status, job = call(
        "POST", f"{server}/sessions/{session}/compare", token=ALPHA, body={"vertices": [[0, 0, 1]], "weights": [1.0]}
    )
    assert status == 202
    while call("GET", f"{server}/jobs/{job['id']}", token=ALPHA)[1]["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.2)
    ids = {"session_id": session, "job_id": job["id"], "kind": "confidence"}
    rank = {"GET": 0, "POST": 1, "DELETE": 3}
    ordered = sorted(http, key=lambda r: (rank[r[0]] + (r[1].endswith("/stop")), r[1].startswith("/sessions")))
    cells = 0
    for method, path in ordered:
        if path in PUBLIC:
            url = path.format(**ids)
            for token in (None, GAMMA_WRONG, BETA, ALPHA):
                status, _ = call(method, f"{server}{url}", token=token)
                assert status == 200, (method, path, token, status)
                cells += 1
            continue
        url, body, content_type = valid_request(method, path, ids, frames[1])
        wrong = [(token, {401}) for token in (None, GAMMA_WRONG, *NON_ASCII_WRONG)]
        for token, expected in (*wrong, (BETA, {404} if "{" in path else {200, 201})):
            status, answer = call(method, f"{server}{url}", token=token, body=body, content_type=content_type)
            cells += 1
            assert status in expected, (method, path, token, status, answer)
            text = answer.decode(errors="replace") if isinstance(answer, bytes) else json.dumps(answer)
            assert (session not in text and job["id"] not in text) or "{" in path, (method, path, token, text[:300])
        status, answer = call(method, f"{server}{url}", token=ALPHA, body=body, content_type=content_type)
        cells += 1
        assert 200 <= status < 300, (method, path, status, answer)
    # the WebSockets: no token, a wrong one, another station's, the owner's
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    utf8_wrong = urllib.parse.quote("gamma-✓-token-9999")
    for route in sockets:
        url = f"{server.replace('http', 'ws')}{route.replace('{session_id}', created['id'])}"
        for token, code in ((None, 1008), (GAMMA_WRONG, 1008), (utf8_wrong, 1008), (BETA, 4404)):
            with connect(url + (f"?token={token}" if token else ""), open_timeout=10) as ws:
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == code, (route, token, closed.value)
            cells += 1
        for token in NON_ASCII_WRONG:  # in the Authorization header
            with connect(url, open_timeout=10, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008, (route, token, closed.value)
            cells += 1
        with connect(url, open_timeout=10, additional_headers={"Authorization": f"Bearer {ALPHA}"}) as ws:
            if route.endswith("/live"):
                hello = json.loads(ws.recv(timeout=10))
                assert hello["type"] == "hello" and hello["session"] == created["id"]
            else:  # the owner's stream takes frames: a bad one is answered, not closed
                ws.send(b"\x00")
                answer = json.loads(ws.recv(timeout=10))
                assert answer["type"] == "refused" and answer["status"] == 422
        cells += 1
    for token in (None, GAMMA_WRONG, BETA, ALPHA):  # /static: public files, the same for everyone
        status, body = call("GET", f"{server}/static/app.js", token=token)
        assert status == 200 and len(body) > 100
        cells += 1
    report.add(
        "hostile input",
        "tokens x routes (every route of the app, the WebSocket, /static, /): none, wrong, another station's, own",
        amount=f"{len(http)} HTTP routes + {len(sockets)} WebSockets + /static, {cells} requests",
        result="no token / wrong token (ASCII or not): 401 (WebSocket 1008); other station: 404 / close 4404 or "
        f"only its own data; owner: 2xx; {len(PUBLIC & {p for _, p in http})} public routes hold no station data",
    )
