"""Settings: defaults, the TOML config file and the environment, in that order of precedence."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.settings import Settings, station_tokens


def test_the_environment_wins_over_the_config_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "scanfuse.toml"
    config.write_text('tokens = "a=aaaaaaaa1"\n[server]\nport = 8123\n[fusion]\nvoxel_size_m = 0.02\n')
    monkeypatch.setenv("SCANFUSE_CONFIG", str(config))
    monkeypatch.setenv("SCANFUSE_SERVER__PORT", "9001")
    settings = Settings()
    assert settings.server.port == 9001 and settings.fusion.voxel_size_m == 0.02
    assert station_tokens(settings) == {"aaaaaaaa1": "a"}
    monkeypatch.setenv("SCANFUSE_CONFIG", str(tmp_path / "missing.toml"))
    with pytest.raises(ValueError, match=r"missing\.toml, which does not exist"):
        Settings()


def test_malformed_tokens_are_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SCANFUSE_CONFIG", raising=False)
    monkeypatch.setenv("SCANFUSE_TOKENS", "alpha=short,beta")
    with pytest.raises(ValueError, match="'alpha=short' is not 'station=token'"):
        station_tokens(Settings())


def test_the_kernel_setting_reaches_the_sessions_cells(monkeypatch: pytest.MonkeyPatch) -> None:
    """SCANFUSE_FUSION__KERNEL_SIGMA_CELLS sets the sigma of the cells' lambda, stated by the snapshot in metres."""
    import numpy as np

    from service.api.app import create_app

    monkeypatch.setenv("SCANFUSE_FUSION__KERNEL_SIGMA_CELLS", "1.0")
    app = create_app(Settings(data_dir=None, tokens=""))
    manager = app.state.api.manager
    session = manager.create(station="local", source={"kind": "push"}, voxel_size=0.02, fidelity=True)
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-0.2, 0.2, (2000, 2)), np.zeros(2000)]
    session.scan.cloud.integrate(points, np.tile(np.eye(3) * 1e-6, (2000, 1, 1)))
    assert session.status()["kernel_sigma_m"] == 0.02  # one cell of 2 cm
    session.stop()
    monkeypatch.setenv("SCANFUSE_FUSION__KERNEL_SIGMA_CELLS", "9")
    with pytest.raises(ValueError, match="kernel_sigma_cells"):
        Settings()


def test_tracking_settings_are_the_tracking_bounds_and_reach_a_session(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every field of SCANFUSE_TRACKING__* is a bound of fusion.tracking.TrackingBounds with its default, and a
    session created by the server tracks with the value set."""
    import dataclasses

    from fusion.tracking import TrackingBounds
    from service.api.app import create_app

    defaults = {f.name: f.default for f in dataclasses.fields(TrackingBounds)}
    assert Settings().tracking.model_dump().items() <= defaults.items()
    monkeypatch.setenv("SCANFUSE_TRACKING__MIN_INLIER_RATIO", "0.55")
    app = create_app(Settings(data_dir=None, tokens=""))
    session = app.state.api.manager.create(station="local", source={"kind": "push"}, voxel_size=0.02, fidelity=True)
    try:
        assert session.scan.tracking_bounds.min_inlier_ratio == 0.55
    finally:
        session.stop()
    monkeypatch.setenv("SCANFUSE_TRACKING__MIN_INLIER_RATIO", "1.5")
    with pytest.raises(ValueError, match="min_inlier_ratio"):
        Settings()


def test_the_server_runs_at_its_gil_switch_interval_and_gives_the_old_one_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """SCANFUSE_SERVER__GIL_SWITCH_INTERVAL_S is the process's switch interval while the app runs (its lifespan)."""
    import asyncio
    import sys

    from service.api.app import create_app

    before = sys.getswitchinterval()
    monkeypatch.setenv("SCANFUSE_SERVER__GIL_SWITCH_INTERVAL_S", "0.0025")
    app = create_app(Settings(data_dir=None, tokens="", server={"default_session": False}))
    seen: list[float] = []

    async def serve() -> None:
        async with app.router.lifespan_context(app):
            seen.append(sys.getswitchinterval())

    asyncio.run(serve())
    assert seen == [pytest.approx(0.0025)] and sys.getswitchinterval() == pytest.approx(before)
    assert Settings().server.gil_switch_interval_s == 0.0025
    monkeypatch.setenv("SCANFUSE_SERVER__GIL_SWITCH_INTERVAL_S", "0")
    with pytest.raises(ValueError, match="gil_switch_interval_s"):
        Settings()
