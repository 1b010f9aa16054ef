"""All settings in one place: environment variables with the prefix ``SCANFUSE_`` (nested with ``__``).

Example: ``SCANFUSE_ANALYSIS__SCALE=2.0 scanfuse figures``. The factories below turn settings into the
plain keyword arguments of the numerical core, which never sees a settings object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class AnalysisSettings(BaseModel):
    """Parameters of the local fits (fusion.analyze)."""

    scale: float = Field(1.0, gt=0, description="global scale sigma of Eq. 11 (sigma_i = scale * eta_i)")
    k: int = Field(8, ge=1, description="neighbours for the local spacing eta_i")
    cutoff: float = Field(3.0, gt=0, description="kernel truncation radius in units of sigma_i")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SCANFUSE_", env_nested_delimiter="__", extra="ignore")

    analysis: AnalysisSettings = AnalysisSettings()
    out_dir: Path = Field(Path("out"), description="where commands write their results by default")


def analysis_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for fusion.analyze / fusion.scale_space."""
    return {"k": settings.analysis.k, "cutoff": settings.analysis.cutoff}
