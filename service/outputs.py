"""Plain-data views of the fusion results, for JSON files now and the HTTP API later."""

from __future__ import annotations

from typing import Any

import numpy as np

from fusion import CloudSnapshot
from fusion.regions import Region


def region_to_dict(region: Region) -> dict[str, Any]:
    """A region as JSON-ready data (metres; the suggested view looks from position at target)."""

    def vec(values: Any) -> list[float]:
        return [round(float(v), 6) for v in values]

    return {
        "id": region.id,
        "kind": region.kind,
        "centroid": vec(region.centroid),
        "bbox_min": vec(region.bbox_min),
        "bbox_max": vec(region.bbox_max),
        "point_count": region.point_count,
        "area_m2": round(region.area_m2, 6),
        "mean_confidence": round(region.mean_confidence, 4),
        "normal": vec(region.normal),
        "next_view": {"position": vec(region.next_view_position), "target": vec(region.next_view_target)},
        "gain": round(region.gain, 6),
    }


def cloud_summary(snapshot: CloudSnapshot) -> dict[str, Any]:
    """Headline numbers of a fused cloud."""
    confidence = snapshot.confidence
    return {
        "cells": len(snapshot),
        "voxel_size_m": snapshot.voxel_size,
        "mean_confidence": round(float(np.mean(confidence)), 4) if len(snapshot) else None,
        # the distribution of the cells' 1 - 3 lambda (higher = surer): its deciles, 0 % to 100 %
        "confidence_deciles": [round(float(q), 4) for q in np.quantile(confidence, np.linspace(0, 1, 11))]
        if len(snapshot)
        else None,
        "kernel_sigma_m": snapshot.kernel_sigma_m,
        "observations": int(snapshot.count.sum()),
    }
