"""loop_core's layers (pyproject.toml ``[tool.importlinter]``, docs/architecture.md "Layers"):
checked by import-linter, with its other contracts (Hydra and OmegaConf imported by the config
layer only), and every module of the package has its place in them."""

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

from tests import ROOT


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def _layers() -> dict:
    (contract,) = [c for c in _contracts() if c["type"] == "layers"]
    return contract


def test_every_module_of_loop_core_has_a_layer():
    named = {m.strip() for layer in _layers()["layers"] for m in layer.replace(":", "|").split("|")}
    package = ROOT / "loop_core"
    modules = {p.stem for p in package.glob("*.py") if p.stem != "__init__"}
    modules |= {p.parent.name for p in package.glob("*/__init__.py") if p.parent.name != "conf"}
    assert modules - named == set(), "put these modules in a layer of pyproject.toml"
    assert named - modules == set(), "these layers name no module of loop_core"


def test_imports_keep_to_the_contracts():
    exe = Path(sys.executable).with_name("lint-imports")
    command = [str(exe)] if exe.is_file() else [shutil.which("lint-imports") or "lint-imports"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert f"{len(_contracts())} kept, 0 broken" in done.stdout
