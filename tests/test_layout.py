"""The package's shape: one-way imports and a numerical core free of heavy dependencies."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules_after_import(statement: str, *, top_level: bool = True) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return {name.split(".")[0] if top_level else name for name in out.split()}


def test_fusion_imports_neither_open3d_fastapi_nor_depthai() -> None:
    # fusion loads its public names on first use: touch them all.
    loaded = _modules_after_import("import fusion, fusion.reference; [getattr(fusion, n) for n in fusion.__all__]")
    assert "numpy" in loaded and "scipy" in loaded
    assert not loaded & {"open3d", "fastapi", "depthai", "ingest", "service", "matplotlib", "uvicorn"}


def test_ingest_does_not_import_service() -> None:
    loaded = _modules_after_import("import ingest, ingest.ply, ingest.sample_data")
    assert "service" not in loaded


def test_ingest_loads_only_the_fusion_modules_it_uses() -> None:
    loaded = _modules_after_import("import ingest", top_level=False)
    fusion_modules = {name for name in loaded if name.split(".")[0] == "fusion"}
    assert fusion_modules == {"fusion", "fusion._validation", "fusion.poses"}
    assert "scipy.spatial" not in loaded  # rotations from quaternions load it when first asked for


def test_imports_go_one_way_in_every_module_even_lazily() -> None:
    """service -> ingest -> fusion: no module of fusion names ingest or service, none of ingest names service."""
    wrong: list[str] = []
    for package, forbidden in (("fusion", {"ingest", "service"}), ("ingest", {"service"})):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                where = f"{path.relative_to(ROOT)}:{node.lineno}"
                wrong += [f"{where} imports {name}" for name in names if name.split(".")[0] in forbidden]
    assert not wrong, wrong


def test_fusion_cloud_maps_is_the_function_whichever_import_comes_first() -> None:
    for statement in (
        "import fusion; fusion.snapshot_fits",
        "import fusion.cloud_maps; import fusion",
        "from fusion.cloud_maps import snapshot_fits; import fusion",
    ):
        code = f"{statement}; print(type(fusion.cloud_maps).__name__, fusion.cloud_maps.__module__)"
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
        assert out.split() == ["function", "fusion.cloud_maps"], statement
