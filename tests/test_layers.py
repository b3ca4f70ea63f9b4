"""The package layers (docs/architecture.md): what each command imports, checked in a fresh
interpreter, so that a report needs no simulator and a suite loads only its own."""

import json
import subprocess
import sys

import pytest

SIMULATORS = ("torch", "gymnasium", "gymnasium_robotics", "metaworld", "mujoco", "minari",
              "faiss", "ray")


def imported_after(code: str, modules: tuple[str, ...]) -> list[str]:
    """Which of ``modules`` a fresh interpreter has imported after running ``code``."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps([m for m in {list(modules)!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_report_needs_no_simulator_and_no_torch():
    # tracking.report reads the suites' names and tasks from preforl.catalog
    assert imported_after("import tracking.report, preforl.catalog", SIMULATORS) == []


@pytest.mark.parametrize("suite, absent", [
    ("metaworld", ("gymnasium_robotics", "faiss", "ray", "mlflow")),
    ("maze2d", ("metaworld", "faiss", "ray", "mlflow")),
])
def test_a_suite_loads_only_its_own_simulators(suite, absent):
    assert imported_after(f"from preforl.suites import get_suite; get_suite({suite!r})",
                          absent) == []


def test_the_library_imports_neither_ray_nor_mlflow():
    code = ("import preforl.run, preforl.trainer, preforl.algorithms, preforl.suites\n"
            "from preforl.suites import get_suite\n"
            "[get_suite(name) for name in ('metaworld', 'maze2d', 'adroit', 'sparse-mujoco', "
            "'antmaze')]")
    assert imported_after(code, ("ray", "mlflow")) == []
