"""The pure core imports no I/O or UI library (STYLE.md habit 1)."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["goalgrasp_data.geometry", "goalgrasp_data.scene.model"])
def test_core_imports_no_io_libraries(module):
    code = (f"import sys, {module}; bad = [m for m in ('h5py', 'click', 'yaml', 'rerun', 'open3d', 'cv2') "
            "if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_cli_help_is_fast_to_import():
    code = "import sys, goalgrasp_data.cli; print(','.join(m for m in ('open3d', 'trimesh', 'torch') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
