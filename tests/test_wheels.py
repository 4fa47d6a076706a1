"""loop-core and a bundled plugin as wheels, installed (not editable) in a fresh venv, used from a
folder outside the checkout: the configs are package data, the plugin's presets come through its
own hook, nothing reads the source tree.

The fresh venv gets the third-party dependencies (torch, torchvision, numpy, hydra, ...) of this
test environment through a ``.pth`` file that points at a folder of links to them, every LOOP
distribution and editable-install hook left out; pip then installs the two wheels with dependency
resolution (so their requirements are checked against what is there), offline.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from tests import ROOT

PY = sys.executable

pytestmark = pytest.mark.slow


def _run(args, cwd, timeout=600, env=None):
    out = subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True,
                         timeout=timeout, env=env)
    assert out.returncode == 0, f"{args}\nstdout:\n{out.stdout[-3000:]}\nstderr:\n{out.stderr[-3000:]}"
    return out


def _is_loop(name: str) -> bool:
    low = name.lower()
    return low.startswith(("loop_", "loop-", "__editable__", "_loop")) or low == "loop"


def _dependencies_folder(dst: Path) -> Path:
    """Links to every top-level entry of this environment's site-packages except LOOP's own
    distributions (packages, dist-infos) and the editable-install hooks."""
    site = Path(sysconfig.get_paths()["purelib"])
    dst.mkdir()
    for entry in site.iterdir():
        if _is_loop(entry.name) or entry.suffix == ".pth" or entry.name in ("pip", "setuptools"):
            continue
        (dst / entry.name).symlink_to(entry)
    return dst


def _sources(dst: Path) -> Path:
    """A copy of the checkout's sources (pip builds in the source folder: keep the tree clean)."""
    import shutil

    top = {".git", ".venv", "runs", "data", "outputs", ".wheels", "docs", "bench"}  # the root's only
    anywhere = shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".pytest_cache",
                                      ".hypothesis")

    def skip(folder, names):
        ignored = set(anywhere(folder, names))
        if Path(folder).resolve() == ROOT:
            ignored |= top & set(names)
        return ignored

    shutil.copytree(ROOT, dst, ignore=skip)
    return dst


def test_wheels_install_and_run_outside_the_checkout(tmp_path):
    wheels = tmp_path / "wheels"
    src = _sources(tmp_path / "src")
    for project in (src, src / "plugins" / "yolov3"):
        _run([PY, "-m", "pip", "--disable-pip-version-check", "wheel", "-q", "--no-deps",
              "--no-build-isolation", "-w", wheels, project], cwd=tmp_path)
    built = sorted(p.name for p in wheels.glob("*.whl"))
    assert [n.split("-")[0] for n in built] == ["loop_core", "loop_yolov3"], built
    import zipfile

    core = zipfile.ZipFile(next(wheels.glob("loop_core-*.whl"))).namelist()
    for member in ("loop_core/conf/train.yaml", "loop_core/conf/dataset/tiny.yaml",
                   "loop_core/data/formats/native.py", "loop_core/kit/formats.py"):
        assert member in core, member
    plugin = zipfile.ZipFile(next(wheels.glob("loop_yolov3-*.whl"))).namelist()
    assert "loop_yolov3/conf/detector/yolov3_tiny.yaml" in plugin

    venv = tmp_path / "venv"
    _run([PY, "-m", "venv", "--without-pip", venv], cwd=tmp_path)
    vpy = venv / "bin" / "python"
    vsite = Path(_run([vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                      cwd=tmp_path).stdout.strip())
    deps = _dependencies_folder(tmp_path / "deps")
    (vsite / "zz_test_dependencies.pth").write_text(f"{deps}\n")
    _run([PY, "-m", "pip", "--disable-pip-version-check", "--python", vpy, "install", "-q",
          "--no-index", *sorted(wheels.glob("*.whl"))], cwd=tmp_path)

    work = tmp_path / "elsewhere"  # not the checkout, not below it
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LOOP_CONF")}
    env["PYTHONNOUSERSITE"] = "1"
    where = _run([vpy, "-c", "import loop_core, loop_yolov3; print(loop_core.__file__); "
                  "print(loop_yolov3.__file__)"], cwd=work, env=env).stdout.split()
    assert all(Path(w).is_relative_to(vsite) for w in where), where  # the wheels, not the tree
    loop = venv / "bin" / "loop"

    plugins = _run([loop, "plugins"], cwd=work, env=env).stdout
    rows = {line.split()[0]: line.split() for line in plugins.splitlines() if line.strip()}
    assert rows["yolov3"][1:3] == ["detector", "loop-yolov3"]
    assert "sift" not in rows and "ssd" not in rows  # only what was installed
    assert rows["yolov3_tiny"][1:3] == ["yolov3", "loop-yolov3"]  # the plugin's own preset
    assert "native" in rows and "cvat" in rows  # the core's formats, through the hook

    data = work / "data" / "tiny"
    _run([loop, "synth", "dataset=tiny", f"out={data}", "workers=1", "contact_sheets=false",
          "dataset.synth.frames=4", "progress=false",
          "dataset.synth.scenes={homogeneous: 1, wood: 1, black: 0, clutter: 1}"],
         cwd=work, env=env)
    assert (data / "dataset.yaml").is_file()

    model = work / "model"
    _run([loop, "train", "dataset=tiny", f"dataset.root={data}", "train=smoke", "train.epochs=1",
          "train.freeze_backbone_epochs=0", "train.batch_size=2", "detector=yolov3_tiny",
          "detector.input_size=128", "progress=false", f"out={model}"], cwd=work, env=env)
    assert (model / "best.ckpt").is_file() and (model / "last.ckpt").is_file()
