"""All settings in one place: environment variables with the prefix ``SCANFUSE_`` (nested with ``__``).

Example: ``SCANFUSE_ANALYSIS__SCALE=2.0 scanfuse figures``. The factories below turn settings into the
plain keyword arguments of the numerical core, which never sees a settings object.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict, TomlConfigSettingsSource

from fusion.tracking import TrackingBounds

_BOUNDS = TrackingBounds()


class AnalysisSettings(BaseModel):
    """Parameters of the local fits (fusion.analyze)."""

    scale: float = Field(
        1.5,
        gt=0,
        description="global scale sigma of Eq. 11 (sigma_i = scale * eta_i): the default --scale of scanfuse "
        "figures, resample and reconstruct (1.5, as their flags have always defaulted to; fusion.analyze's own "
        "default is 1.0)",
    )
    k: int = Field(8, ge=1, description="neighbours for the local spacing eta_i")
    cutoff: float = Field(3.0, gt=0, description="kernel truncation radius in units of sigma_i")


class IngestSettings(BaseModel):
    """Which frames come in and which pixels become points (ingest.open_source / ingest.frame_to_points)."""

    source: str = Field("recording", description="oak, recording, dataset or synthetic")
    path: Path | None = Field(None, description="recording or dataset folder (default: the shipped recording)")
    realtime: bool = Field(False, description="replay recordings at the recorded rate instead of as fast as possible")
    stride: int = Field(1, ge=1, description="keep every n-th pixel row and column")
    min_depth_m: float = Field(0.1, ge=0, description="nearer pixels are dropped")
    max_depth_m: float = Field(8.0, gt=0, description="farther pixels are dropped")
    min_confidence: int | None = Field(None, ge=0, le=255, description="drop stereo pixels below this confidence")


class FusionSettings(BaseModel):
    """The fused cloud (fusion.FusedCloud)."""

    voxel_size_m: float = Field(0.01, gt=0, description="cell size of the fused cloud, metres")
    kernel_sigma_cells: float = Field(
        1.5,
        ge=0.25,
        le=2.5,
        description="sigma of the kernel phi (Eq. 11) of the cells' lambda, in cells (1.5: measured on the shipped "
        "recording, docs/BENCHMARKS.md; a refresh costs about its cube)",
    )
    fidelity: bool = Field(
        True,
        description="weight observations by their confidence and noise (Sec. 6.2); scanfuse replay, merge and "
        "batch merge turn it off with --no-fidelity",
    )


class TrackingSettings(BaseModel):
    """What a frame without a pose must satisfy to be fused (fusion.tracking.TrackingBounds: defaults and docs)."""

    min_inlier_ratio: float = Field(_BOUNDS.min_inlier_ratio, ge=0, le=1, description="pixels that found the model")
    max_normalised_rmse: float = Field(_BOUNDS.max_normalised_rmse, gt=0, description="rms residual / sensor sigma")
    min_condition: float = Field(
        _BOUNDS.min_condition, ge=0, le=1, description="smallest/largest eigenvalue of the normal equations"
    )
    max_speed_m_s: float = Field(_BOUNDS.max_speed_m_s, gt=0, description="camera speed bound, m/s")
    max_speed_deg_s: float = Field(_BOUNDS.max_speed_deg_s, gt=0, description="rotation speed bound, degrees/s")
    max_prior_deviation_m: float = Field(
        _BOUNDS.max_prior_deviation_m, gt=0, description="distance from the constant-velocity prediction, m"
    )
    max_prior_deviation_deg: float = Field(
        _BOUNDS.max_prior_deviation_deg, gt=0, description="rotation from the constant-velocity prediction, degrees"
    )


class RegionSettings(BaseModel):
    """Low-confidence regions (fusion.low_confidence_regions)."""

    confidence_threshold: float = Field(0.7, ge=0, le=1, description="cells below it are 'uncertain'")
    min_count: int = Field(3, ge=0, description="cells with fewer observations are 'sparse'")
    min_cells: int = Field(3, ge=1, description="smaller regions are dropped")
    standoff_m: float = Field(0.5, gt=0, description="distance of the suggested viewpoint from the region")
    max_extent_m: float = Field(
        0.5, gt=0, description="wider low-confidence areas are cut along a fixed grid of cubes this size"
    )


class PlannerSettings(BaseModel):
    """Where to scan next (fusion.next_views): the station's workspace, the sensor's limits and the trade-offs."""

    workspace: Literal["sphere", "hemisphere", "ring", "free"] = Field(
        "sphere", description="where the camera can go: around the object, its upper half, a turntable ring, or free"
    )
    radius_m: float | None = Field(
        None,
        gt=0,
        description="distance of the workspace from the object's centre (none: where the object fits the view)",
    )
    center: tuple[float, float, float] | None = Field(
        None, description="the object's centre, world frame (none: the centre of the surface seen)"
    )
    object_radius_m: float | None = Field(
        None, gt=0, description="the object lies within this of the centre: only that counts (none: all surface seen)"
    )
    up: tuple[float, float, float] = Field((0.0, 0.0, 1.0), description="the world's up: hemisphere, ring, image up")
    min_range_m: float = Field(0.2, ge=0, description="nearest range the sensor measures")
    max_range_m: float = Field(2.0, gt=0, description="farthest range a view is planned for")
    max_incidence_deg: float = Field(75.0, gt=0, lt=90, description="steepest incidence the sensor measures at")
    travel_per_m: float = Field(0.25, ge=0, description="a view's gain is multiplied by exp(-this * metres travelled)")
    positions: int = Field(96, ge=4, le=10_000, description="candidate camera positions in the workspace")
    seen_voxel_cells: int = Field(
        4, ge=1, le=64, description="edge of the voxels of the seen-empty layer (where frames saw no surface), in cells"
    )
    no_return_range_m: float = Field(
        1.5, gt=0, description="rays that measured nothing count as looked at up to this range"
    )


class ServerSettings(BaseModel):
    """The HTTP server (scanfuse serve)."""

    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=1, le=65535)
    queue_size: int = Field(8, ge=1, description="frames a session may hold waiting for fusion (then 429)")
    max_frame_bytes: int = Field(16 * 2**20, ge=1024, description="largest frame body accepted")
    max_json_bytes: int = Field(
        2**20, ge=1024, description="largest JSON body accepted (every body but a frame's; parsing costs ~10x its size)"
    )
    frame_workers: int = Field(
        4, ge=1, le=64, description="threads decoding and journaling pushed frames (their own: never starved)"
    )
    group_commit_frames: int = Field(
        8,
        ge=1,
        description="the most frames waiting on one stream (WS /sessions/{id}/ingest) that are decoded side by side "
        "and journaled with one fsync per file (at most queue_size); 1: each frame committed on its own",
    )
    job_workers: int = Field(1, ge=1, le=64, description="threads running background jobs (resample, reconstruct)")
    jobs_pending: int = Field(8, ge=1, description="jobs a station may have waiting or running at once (then 429)")
    jobs_kept: int = Field(32, ge=1, description="finished jobs (and their result files) kept")
    sessions_per_station: int = Field(16, ge=1, description="sessions a station may hold at once (then 429)")
    max_cells_per_session: int = Field(
        4_000_000,
        ge=1,
        description="cells a session's cloud may hold (~200 bytes each: 4 M ~ 0.8 GB); then its frames are refused "
        "with 403 and a source session stops",
    )
    station_queued_frame_bytes: int = Field(
        256 * 2**20,
        ge=2**20,
        description="bytes of decoded frames a station may have waiting for fusion over all its sessions (then 429; "
        "a 4096x4096 frame holds 64 MiB)",
    )
    station_disk_bytes: int = Field(
        20 * 2**30,
        ge=2**20,
        description="bytes a station's sessions may hold in the data dir (journals, compressed); then frames are "
        "refused with 403 until it deletes sessions",
    )
    max_source_passes: int = Field(
        100, ge=1, description="passes a looping recording session reads, counted over restarts; then it stops"
    )
    reconnect_timeout_s: float = Field(
        300.0, gt=0, description="a camera session whose device stays away this long fails (status: reconnect)"
    )
    max_shed_stride: int = Field(
        8,
        ge=1,
        description="when fusion falls behind (a frame waiting), pushed frames are fused at twice, then (a quarter of "
        "queue_size waiting) four times the session's pixel stride, and coarser by powers of two when shed_latency_s "
        "asks, up to this one, before any is refused (1: never); each frame's stride is journaled",
    )
    shed_latency_s: float = Field(
        0.1,
        gt=0,
        description="a pushed frame with frames ahead of it is also fused at a coarser stride (up to max_shed_stride) "
        "when at the finer one it would be fused later than this after it came, by the time the session's recent "
        "frames took at their strides",
    )
    shed_idle_latency_s: float = Field(
        0.2,
        gt=0,
        description="a pushed frame with nothing ahead of it is fused at the session's own stride unless, by the time "
        "the session's recent frames took, that would take longer than this (its worker is idle, but the cores may "
        "be busy with other sessions): then at the finest coarser stride within it. inf: always its own stride",
    )
    shed_frame_share: float = Field(
        1.0,
        ge=0,
        description="a pushed frame is fused no finer than the finest stride that the session's recent frames took "
        "at most this share of its camera's frame interval to fuse at (the interval from the frames' sequence "
        "numbers and timestamps: a station that drops frames while it waits leaves gaps), so that a session keeps "
        "up with its camera even when its station keeps few frames in the server's hands. 0: off",
    )
    gil_switch_interval_s: float = Field(
        0.001,
        gt=0,
        le=0.1,
        description="the server's sys.setswitchinterval: how long a thread running Python code holds the GIL while "
        "another waits. Python's 5 ms made the fusion worker wait up to that long each time it came back from a "
        "compiled kernel while request, live and statistics threads ran Python (docs/BENCHMARKS.md)",
    )
    ws_compression: bool = Field(
        False,
        description="offer permessage-deflate on WebSockets (the live stream and the ingest stream): off, since "
        "compressing a 600 KB RAW16 frame costs the station and the server CPU that fusion needs "
        "(docs/BENCHMARKS.md), and a PNG is compressed already",
    )
    min_voxel_size_m: float = Field(
        0.002, gt=0, description="smallest voxel_size_m a session may ask for (finer cells: memory grows as 1/size^3)"
    )
    max_compare_samples: int = Field(
        2_000_000,
        ge=1,
        description="quadrature samples a compare job may take (its faces split to a quarter of the cell size, at "
        "most 64 per side; ~64 bytes each: 2 M ~ 130 MB)",
    )
    resample_growth: float = Field(4.0, ge=1, description="a resample target may be at most this many times the cells")
    max_resample_points: int = Field(2_000_000, ge=1, description="largest resample target")
    max_reconstruct_resolution: int = Field(
        256, ge=8, le=512, description="largest reconstruct resolution (a grid of resolution^3 cells)"
    )
    default_session: bool = Field(True, description="start one session replaying the shipped recording in a loop")
    source: Literal["recording", "oak"] = Field("recording", description="the default session's source")
    recording: Path | None = Field(None, description="recording of the default session (default: the shipped one)")
    header_timeout_s: float = Field(10.0, gt=0, description="a request's line and headers must arrive within it (408)")
    body_timeout_s: float = Field(60.0, gt=0, description="a request's body must arrive within it of its start (408)")
    source_roots: list[Path] = Field(
        default_factory=list,
        description="folders under which POST /sessions may open recordings and datasets (besides the shipped "
        "samples and the default recording); any other path is refused with 403",
    )

    def default_recording(self) -> Path:
        from ingest.sample_data import DEFAULT_RECORDING, sample_path

        return self.recording if self.recording is not None else sample_path(DEFAULT_RECORDING)


class BatchSettings(BaseModel):
    """scanfuse batch (service.batch): where it runs and how the store is cut."""

    scheduler: str | None = Field(
        None, description="Dask scheduler address or local[:N] (none: in this process); --scheduler overrides"
    )
    tile_cells: int = Field(64, ge=8, description="tile edge of the store, in cells")
    stride: int = Field(2, ge=1, description="the map volumes sample every stride-th cell centre")


class Settings(BaseSettings):
    """Environment variables win over the config file (TOML, ``$SCANFUSE_CONFIG``, default ./scanfuse.toml when
    it exists, same names without the prefix: ``[server] port = 8001``), which wins over the defaults."""

    model_config = SettingsConfigDict(env_prefix="SCANFUSE_", env_nested_delimiter="__", extra="ignore")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        path = Path(os.environ.get("SCANFUSE_CONFIG", "scanfuse.toml"))
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if path.is_file():
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path))
        elif "SCANFUSE_CONFIG" in os.environ:
            raise ValueError(f"SCANFUSE_CONFIG names {path}, which does not exist")
        return tuple(sources)

    analysis: AnalysisSettings = AnalysisSettings()
    ingest: IngestSettings = IngestSettings()
    fusion: FusionSettings = FusionSettings()
    regions: RegionSettings = RegionSettings()
    planner: PlannerSettings = PlannerSettings()
    tracking: TrackingSettings = TrackingSettings()
    server: ServerSettings = ServerSettings()
    batch: BatchSettings = BatchSettings()
    tokens: str = Field("", description="station tokens: 'station=token,station2=token2' (none: local use only)")
    data_dir: Path | None = Field(
        Path("scanfuse-data"), description="where sessions and their recordings live (empty: nothing is kept)"
    )
    out_dir: Path = Field(Path("out"), description="where commands write their results by default")


def analysis_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for fusion.analyze / fusion.scale_space and what runs them (the scale is separate:
    commands take it from --scale, else ``settings.analysis.scale``)."""
    return {"k": settings.analysis.k, "cutoff": settings.analysis.cutoff}


def source_options(settings: Settings) -> tuple[str, dict[str, Any]]:
    """(kind, options) for ingest.open_source; recordings and datasets default to the shipped recording."""
    from ingest.sample_data import DEFAULT_RECORDING, sample_path

    ingest = settings.ingest
    options: dict[str, Any] = {}
    if ingest.source in ("recording", "dataset"):
        options["path"] = ingest.path if ingest.path is not None else sample_path(DEFAULT_RECORDING)
    if ingest.source == "recording":
        options["realtime"] = ingest.realtime
    return ingest.source, options


def points_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for ingest.frame_to_points."""
    ingest = settings.ingest
    if ingest.min_depth_m >= ingest.max_depth_m:
        raise ValueError(
            f"SCANFUSE_INGEST__MIN_DEPTH_M ({ingest.min_depth_m}) must be below "
            f"SCANFUSE_INGEST__MAX_DEPTH_M ({ingest.max_depth_m})"
        )
    return {
        "stride": ingest.stride,
        "min_depth_m": ingest.min_depth_m,
        "max_depth_m": ingest.max_depth_m,
        "min_confidence": ingest.min_confidence,
    }


def station_tokens(settings: Settings) -> dict[str, str]:
    """token -> station name from SCANFUSE_TOKENS; ValueError naming a malformed pair."""
    out: dict[str, str] = {}
    for pair in filter(None, (p.strip() for p in settings.tokens.split(","))):
        name, sep, token = pair.partition("=")
        if not sep or not name.strip() or len(token.strip()) < 8:
            raise ValueError(f"SCANFUSE_TOKENS: {pair!r} is not 'station=token' with a token of 8 or more characters")
        out[token.strip()] = name.strip()
    return out


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) names this machine's loopback."""
    import ipaddress

    name = host.strip().strip("[]").lower().rstrip(".")
    if name == "localhost" or name.endswith(".localhost"):  # RFC 6761: always loopback
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:  # any other name may resolve anywhere (DNS rebinding)
        return False
