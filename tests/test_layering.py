"""The numerical core imports neither the simulator, nor a viewer, nor a plotting library."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "duckiesim"
CORE = ["se2", "stamp_matching", "relations", "posegraph", "graphslam", "logs.base", "logs.carmen", "logs.rosbag", "scan", "maps", "mapping", "slam", "metrics", "map_agreement", "errors", "outputs", "limits", "yamlio", "compiled",
        *(f"localization.{path.stem}" for path in sorted((PACKAGE / "localization").glob("*.py"))
          if path.stem != "__init__")]
FORBIDDEN_PACKAGES = ("mujoco", "rerun", "matplotlib", "tqdm")
FORBIDDEN_MODULES = {"sim", "world", "world_from_map", "lidar", "runner", "viz", "robot", "resources", "teleop",
                     "mapmaker", "report", "bench", "cli", "experiments", "map_source", "drive", "trajectories",
                     "config", "events"}


def _imports(module: str) -> set[str]:
    path = PACKAGE / (module.replace(".", "/") + ".py")
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "duckiesim":
                names.update(f"duckiesim.{alias.name}" for alias in node.names)
    return names


def test_the_core_list_is_real():
    for module in CORE:
        assert (PACKAGE / (module.replace(".", "/") + ".py")).is_file(), module
    assert "localization.ekf_icp" in CORE and "localization.amcl" in CORE


@pytest.mark.parametrize("module", CORE)
def test_core_module_imports(module):
    for name in _imports(module):
        top = name.split(".")[0]
        assert top not in FORBIDDEN_PACKAGES, f"duckiesim/{module}.py imports {name}"
        if top == "duckiesim" and name != "duckiesim":
            inner = name.split(".", 1)[1]
            assert inner.split(".")[0] not in FORBIDDEN_MODULES, f"duckiesim/{module}.py imports {name}"
            assert inner in CORE or inner == "localization", f"duckiesim/{module}.py imports {name}, not core"


def test_importing_the_localizers_loads_no_simulator():
    code = ("import sys; import duckiesim.localization.ekf_icp, duckiesim.localization.amcl, "
            "duckiesim.localization.registry, duckiesim.slam, duckiesim.metrics; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('mujoco', 'rerun', 'matplotlib') "
            "or m in ('duckiesim.sim', 'duckiesim.world', 'duckiesim.runner')]; print(bad); assert not bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_public_api():
    import duckiesim

    for name in duckiesim.__all__:
        assert getattr(duckiesim, name) is not None
    from duckiesim.localization.base import Localizer
    from duckiesim.runner import run

    assert duckiesim.run is run and duckiesim.Localizer is Localizer
    with pytest.raises(AttributeError):
        duckiesim.no_such_name
