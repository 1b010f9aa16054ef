"""The package's shape: one-way imports and a numerical core free of heavy dependencies."""

from __future__ import annotations

import subprocess
import sys


def _modules_after_import(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return {name.split(".")[0] for name in out.split()}


def test_fusion_imports_neither_open3d_fastapi_nor_depthai() -> None:
    loaded = _modules_after_import("import fusion, fusion.reference")
    assert "numpy" in loaded and "scipy" in loaded
    assert not loaded & {"open3d", "fastapi", "depthai", "ingest", "service", "matplotlib", "uvicorn"}


def test_ingest_does_not_import_service() -> None:
    loaded = _modules_after_import("import ingest, ingest.ply, ingest.sample_data")
    assert "service" not in loaded
