"""``scanfuse figures`` through the installed console script, as a user runs it."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _scanfuse() -> str:
    exe = Path(sys.executable).with_name("scanfuse")
    return str(exe) if exe.exists() else (shutil.which("scanfuse") or "scanfuse")


def test_figures_command_writes_the_seven_figures(tmp_path: Path) -> None:
    out = tmp_path / "figs"
    run = subprocess.run([_scanfuse(), "figures", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == [
        "fig10-active-contour.png",
        "fig3-likelihood-2d.png",
        "fig4-normals-confidence.png",
        "fig5-bunny-slices.png",
        "fig6-noise.png",
        "fig7-scale-space.png",
        "fig8-upsampling.png",
    ]
    assert str(out.resolve()) in run.stdout
    import matplotlib.image as mpimg

    for name in names:
        image = mpimg.imread(out / name)
        assert image.shape[0] > 200 and image.shape[1] > 400
        # a map in the jet colours: strongly red pixels (high values) and blue ones (low) are both present
        rgb = image[..., :3]
        red = (rgb[..., 0] > 0.8) & (rgb[..., 2] < 0.3)
        blue = (rgb[..., 2] > 0.4) & (rgb[..., 0] < 0.1)
        assert red.sum() > 20 and blue.sum() > 1000, name
        assert np.isfinite(image).all()
    # Fig. 8 has two rows of four panels (points, confidence map); Fig. 10 three panels with the contours in red.
    fig8 = mpimg.imread(out / "fig8-upsampling.png")
    assert fig8.shape[1] > 3 * fig8.shape[0]
    fig10 = mpimg.imread(out / "fig10-active-contour.png")[..., :3]
    right = fig10[:, 2 * fig10.shape[1] // 3 :]
    contour_red = (right[..., 0] > 0.9) & (right[..., 1] < 0.2) & (right[..., 2] < 0.2)
    assert contour_red.sum() > 300


def test_figures_command_rejects_bad_scale(tmp_path: Path) -> None:
    run = subprocess.run(
        [_scanfuse(), "figures", "--out", str(tmp_path), "--scale", "-1"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 2
    assert "--scale must be positive" in run.stderr


@pytest.mark.parametrize("argv", [["--help"], ["figures", "--help"]])
def test_help(argv: list[str]) -> None:
    run = subprocess.run([_scanfuse(), *argv], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "figures" in run.stdout
