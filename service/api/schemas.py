"""Pydantic models of every request and response body of the HTTP API (they make its OpenAPI document)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    JsonValue,
    Tag,
    model_validator,
)

from ingest.sources.synthetic import MAX_FRAMES as SYNTHETIC_MAX_FRAMES
from ingest.sources.synthetic import SCENE_NAMES

SessionState = Literal["running", "reconnecting", "stopping", "stopped", "failed"]
TrackingState = Literal["tracking", "lost", "relocalizing"]
JobState = Literal["queued", "running", "done", "failed", "cancelled"]
# the paper's maps: the likelihood F_P (Eq. 5) and C_P (Eq. 6), whose LARGER values mean LESS confidence (the
# paper calls it the confidence map): "uncertainty" names it by what it shows, "confidence" is kept as an alias
MapKind = Literal["likelihood", "uncertainty", "confidence"]
MAP_KINDS = (
    "likelihood: F_P of Eq. 5 (higher: a surface more likely there); uncertainty (alias confidence): C_P of Eq. 6, "
    "the paper's confidence map (HIGHER: LESS sure)"
)
CELL_CONFIDENCE = "cell confidence 1 - 3 lambda_i (Sec. 3.2, Eq. 3 on the cell's observations): 0 to 1, higher = surer"
# x, y, z in metres (a list, not a tuple: OpenAPI 3.0 readers take no prefixItems)
Vector3 = Annotated[list[Annotated[float, Field(strict=True)]], Field(min_length=3, max_length=3)]
# a place a station asks about: within a kilometre of the origin (no scan is larger; far beyond it the kernel's
# squared distances overflow to inf and the maps to NaN)
MAX_COORDINATE_M = 1e3
WorldPoint = Annotated[
    list[Annotated[float, Field(strict=True, ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M, allow_inf_nan=False)]],
    Field(min_length=3, max_length=3),
]
NO_NUL = "^[^\\x00]+$"  # a path: any characters but NUL

BINARY = {"schema": {"type": "string", "format": "binary"}}  # an OpenAPI media type of raw bytes


def string_headers(descriptions: dict[str, str]) -> dict[str, Any]:
    """OpenAPI response headers (string-valued, optional) from their descriptions."""
    return {name: {"description": text, "schema": {"type": "string"}} for name, text in descriptions.items()}


# --- errors ---------------------------------------------------------------------------------------------------


class ValidationIssue(BaseModel):
    """One field that failed validation: where (``["body", "source", "kind"]``), what, and pydantic's type."""

    loc: list[str | int]
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every error answer: a sentence; request validation failures (422) add one issue per field."""

    detail: str
    errors: list[ValidationIssue] | None = Field(None, description="request validation (422): the fields at fault")


# --- sessions -------------------------------------------------------------------------------------------------


def _is_none(value: object) -> bool:
    return value is None  # an option not given is left out of the answer, as the session records it


class _Request(BaseModel):
    """A request body: JSON types as the schema states them (no "1" for 1, no false for 0)."""

    model_config = ConfigDict(strict=True)


class _Source(_Request):
    model_config = ConfigDict(
        extra="forbid", strict=True
    )  # an option another kind takes is an error, not silently ignored

    max_frames: int | None = Field(None, ge=1, exclude_if=_is_none, description="stop after this many frames")


class PushSource(_Request):
    """Frames pushed by the station (``POST /sessions/{id}/frames``)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    kind: Literal["push"] = "push"


class RecordingSource(_Source):
    """A DepthAI recording folder under the allowed source folders."""

    kind: Literal["recording"]
    path: str = Field(..., min_length=1, pattern=NO_NUL, description="recording folder")
    loop: bool = Field(False, description="start again at the end")


class DatasetSource(_Source):
    """A depth dataset folder (TUM RGB-D, ...) under the allowed source folders."""

    kind: Literal["dataset"]
    path: str = Field(..., min_length=1, pattern=NO_NUL, description="dataset folder")


class SyntheticSource(_Source):
    """An analytic scene seen from an orbit, with seeded sensor noise."""

    kind: Literal["synthetic"]
    scene: Literal[SCENE_NAMES] = Field("sphere", description="the scene")  # type: ignore[valid-type]
    frames: int = Field(8, ge=1, le=SYNTHETIC_MAX_FRAMES, description="number of frames")


class OakSource(_Source):
    """A live OAK camera (reopened when it comes back)."""

    kind: Literal["oak"]
    device_id: str | None = Field(
        None, exclude_if=_is_none, description="device id or IP (default: the first one found)"
    )


def _source_kind(value: Any) -> str | None:
    """The tag of a source body; a body without ``kind`` is a push source."""
    if isinstance(value, dict):
        kind = value.get("kind", "push")
        return kind if isinstance(kind, str) else None
    return getattr(value, "kind", None)


SourceSpec = Annotated[
    Annotated[PushSource, Tag("push")]
    | Annotated[RecordingSource, Tag("recording")]
    | Annotated[DatasetSource, Tag("dataset")]
    | Annotated[SyntheticSource, Tag("synthetic")]
    | Annotated[OakSource, Tag("oak")],
    Discriminator(
        _source_kind,
        custom_error_type="source_kind",
        custom_error_message="source kind must be push, recording, dataset, synthetic or oak",
    ),
]


class SessionCreate(_Request):
    source: SourceSpec = Field(default_factory=PushSource)
    voxel_size_m: float | None = Field(None, gt=0, le=1, description="cell size of the fused cloud")
    fidelity: bool | None = Field(None, description="fidelity weights (Sec. 6.2)")


class SessionCreated(BaseModel):
    id: str


class SourceOption(BaseModel):
    label: str
    source: SourceSpec


class SessionSource(BaseModel):
    """What a session fuses, as it was started (paths resolved)."""

    kind: Literal["push", "recording", "dataset", "synthetic", "oak"]
    path: str | None = Field(None, exclude_if=_is_none)
    loop: bool | None = Field(None, exclude_if=_is_none)
    scene: str | None = Field(None, exclude_if=_is_none)
    frames: int | None = Field(None, exclude_if=_is_none)
    device_id: str | None = Field(None, exclude_if=_is_none)
    max_frames: int | None = Field(None, exclude_if=_is_none)


class JournalDamage(BaseModel):
    """Damage a restart found in a push session's journal; the intact frames were restored, nothing was deleted."""

    damaged_frames: int = Field(..., description="acknowledged frames that could not be read back")
    torn_write: bool = Field(..., description="the last write was cut short by the crash (that frame was never acked)")
    quarantine: str | None = Field(None, description="folder beside the journal holding the unreadable bytes")


class Reconnect(BaseModel):
    """A camera session waiting for its device."""

    attempts: int = Field(..., description="reopen attempts so far")
    since: float = Field(..., description="Unix time the device went away")
    gives_up_at: float = Field(..., description="Unix time the session fails if the device is not back")


class SessionStatus(BaseModel):
    id: str
    station: str
    state: SessionState
    error: str | None
    source: SessionSource
    frames_received: int
    disconnects: int
    frames_integrated: int
    frames_rejected: int
    points: int = Field(..., description="points of the fused frames")
    cells: int = Field(..., description="cells of the fused cloud")
    voxel_size_m: float
    mean_confidence: float | None = Field(..., description=f"mean {CELL_CONFIDENCE} (null: no cells)")
    kernel_sigma_m: float | None = Field(None, description="sigma of the kernel phi (Eq. 11) of the cells' lambda, m")
    stale_frames: int = Field(
        0,
        description="frames fused since the cells' statistics (lambda, confidence, normals) were last refreshed: "
        "while frames keep coming they are refreshed beside fusion at most every 0.5 s, else at once",
    )
    tracking: TrackingState | None = Field(
        None,
        description="frames without poses: 'tracking' (fused against the model), 'lost' (the last frame failed "
        "tracking's checks and was not fused; each frame is relocalised), 'relocalizing' (a frame was relocalised; "
        "tracking resumes when the next one confirms it); null while no frame without a pose has come",
    )
    queue_depth: int
    stride: int | None = Field(
        None,
        description="pixel stride of the last frame fused (coarser than the session's while fusion falls behind: "
        "SCANFUSE_SERVER__MAX_SHED_STRIDE); null before any",
    )
    strides: dict[str, int] = Field(default_factory=dict, description="frames fused at each pixel stride")
    fuse_ms: dict[str, float] = Field(
        default_factory=dict,
        description="a moving average of how long this session's frames took to fuse at each pixel stride, ms (what "
        "shedding goes by: SCANFUSE_SERVER__SHED_LATENCY_S)",
    )
    camera_interval_ms: float | None = Field(
        None,
        description="pushed frames: the interval their camera makes frames at, ms, from the last 16 frames' "
        "timestamps over their sequence numbers (frames a station dropped count); a frame is fused no finer than "
        "the finest stride whose fuse_ms fits SCANFUSE_SERVER__SHED_FRAME_SHARE of it. null before 4 frames",
    )
    journal_damage: JournalDamage | None = Field(
        None, description="what a restart found damaged in the session's journal (null: nothing)"
    )
    passes: int | None = Field(None, description="a looping recording: passes read so far, over restarts")
    max_passes: int | None = Field(
        None, description="a looping recording: passes it reads, then stops (SCANFUSE_SERVER__MAX_SOURCE_PASSES)"
    )
    reconnect: Reconnect | None = Field(None, description="while reconnecting: the attempts and when it gives up")
    disk_bytes: int = Field(0, description="bytes of the session's files in the data dir")


class FrameAccepted(BaseModel):
    accepted: Literal[True]
    seq: int
    queue_depth: int
    stride: int = Field(1, description="the pixel stride the frame will be fused at (coarser while fusion is behind)")


# --- cloud, regions, maps -------------------------------------------------------------------------------------


class CloudJson(BaseModel):
    """Every ``step``-th cell of the fused cloud."""

    cells: int = Field(..., description="cells in the cloud")
    step: int = Field(..., description="every step-th cell was kept")
    positions: list[Vector3]
    normals: list[Vector3]
    confidence: list[float] = Field(..., description=CELL_CONFIDENCE)
    count: list[int]


class NextView(BaseModel):
    position: Vector3
    target: Vector3


class RegionOut(BaseModel):
    """A low-confidence region (metres); the suggested view looks from ``next_view.position`` at its target."""

    id: int
    kind: str
    centroid: Vector3
    bbox_min: Vector3
    bbox_max: Vector3
    point_count: int
    area_m2: float
    mean_confidence: float = Field(..., description=f"mean {CELL_CONFIDENCE} of the region's cells")
    normal: Vector3
    next_view: NextView
    gain: float


class GainComponents(BaseModel):
    uncertainty: float = Field(..., description="expected drop of the seen cells' uncertainty, in cells")
    frontier: float = Field(..., description="area of never-observed space the view reveals, in cells")
    unobserved: float = Field(..., description="never-observed voxels it sees, weighted by visibility (Isler 2016)")
    travel_m: float = Field(..., description="distance from the camera's last pose, metres")
    travel_factor: float = Field(..., description="exp(-travel_per_m * travel_m), which the gain includes")


class NextViewOut(BaseModel):
    """A suggested camera pose, with what it is expected to bring."""

    pose: list[float] = Field(
        ..., min_length=16, max_length=16, description="camera-to-world 4x4, row-major, OpenCV camera axes"
    )
    position: Vector3
    target: Vector3 = Field(..., description="the point on the view's axis nearest the object's centre")
    gain: float = Field(..., description="(uncertainty + frontier) * travel_factor, net of the views before it")
    gain_components: GainComponents
    visible_cells: int = Field(..., description="fused cells in the surface its rays reach")


class NextViewsOut(BaseModel):
    views: list[NextViewOut] = Field(..., description="best first; each one's gain counts what those before it bring")


class MapSlice(BaseModel):
    kind: MapKind = Field(..., description=MAP_KINDS)
    shape: list[int] = Field(..., min_length=2, max_length=2, description="rows, columns")
    values: list[list[float]]


class QueryPoints(_Request):
    points: list[WorldPoint] = Field(..., max_length=100_000, description="x, y, z in metres, each within 1 km")


class MapValues(BaseModel):
    kind: MapKind = Field(..., description=MAP_KINDS)
    values: list[float] = Field(..., description="one value per queried point")


# --- jobs -----------------------------------------------------------------------------------------------------


def _all_null(*names: str) -> dict[str, Any]:
    """A JSON Schema matching objects in which each of ``names`` is absent or null."""
    return {"properties": {name: {"type": "null"} for name in names}}


# the smallest global scale of Eq. 11 a job takes: below it the kernels' supports hold no neighbour (5e-324 gave
# an empty reduction in fusion.resampling: a 500)
MIN_SCALE = 0.05


class ResampleRequest(_Request):
    # at least one of target and max_variation (a JSON Schema that code generators read as one model)
    model_config = ConfigDict(strict=True, json_schema_extra={"not": _all_null("target", "max_variation")})

    target: int | None = Field(None, ge=1, le=20_000_000, description="points to end with (below or above now)")
    max_variation: float | None = Field(
        None, gt=0, le=1 / 3, description="error bound on lambda_i: remove while none rises above it (up: insert)"
    )
    up: bool = Field(False, description="with max_variation alone: insert points instead of removing them")
    scale: float = Field(1.5, ge=MIN_SCALE, le=10, description="global scale of Eq. 11")

    @model_validator(mode="after")
    def _target_or_bound(self) -> ResampleRequest:
        if self.target is None and self.max_variation is None:
            raise ValueError("give target (points to end with) or max_variation (an error bound)")
        return self


# a vertex index: within the largest vertex list (an unbounded int overflowed int64: a 500)
FaceIndex = Annotated[int, Field(ge=0, lt=1_000_000)]


class CompareRequest(_Request):
    """A triangle mesh (vertices + faces) or surface samples (vertices + weights, their areas): one of the two.
    Faces must index the vertices and weights be one per vertex (checked by the route: JSON Schema cannot)."""

    # faces or weights, not both (as for ResampleRequest, "not" keeps it one model for code generators)
    model_config = ConfigDict(
        strict=True,
        json_schema_extra={
            "not": {
                "anyOf": [
                    _all_null("faces", "weights"),
                    {
                        "required": ["faces", "weights"],
                        "properties": {"faces": {"type": "array"}, "weights": {"type": "array"}},
                    },
                ]
            }
        },
    )

    vertices: list[Vector3] = Field(
        ..., min_length=1, max_length=1_000_000, description="mesh vertices, or surface samples with weights"
    )
    faces: list[Annotated[list[FaceIndex], Field(min_length=3, max_length=3)]] | None = Field(
        None, min_length=1, max_length=2_000_000, description="triangles"
    )
    weights: list[Annotated[float, Field(ge=0)]] | None = Field(
        None, max_length=1_000_000, description="samples' areas (no faces)"
    )


class ReconstructRequest(_Request):
    resolution: int = Field(128, ge=8, le=512, description="grid cells along the cloud's longest side")
    scale: float = Field(1.5, ge=MIN_SCALE, le=10, description="kernel width in voxels (Eq. 11)")
    iterations: int = Field(300, ge=1, le=5000, description="at most this many level-set steps")


class JobStatus(BaseModel):
    id: str
    kind: Literal["resample", "compare", "reconstruct"]
    session: str = Field(..., description="the session whose cloud it computes on")
    state: JobState
    progress: float = Field(..., ge=0, le=1)
    params: dict[str, JsonValue]
    created: float = Field(..., description="Unix time")
    seconds: float | None = Field(..., description="run time so far, or in all")
    error: str | None
    summary: dict[str, JsonValue] | None = Field(..., description="the result's headline numbers, once done")
    status_url: str
    result_url: str


class HealthStatus(BaseModel):
    status: Literal["ok"]
