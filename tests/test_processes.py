"""loop_core.processes: one writer per output folder (issue 38, item 6; the parent watch of item 2
is tested end to end in tests/test_train_distributed.py and tests/labeling/test_runner.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from loop_core.errors import PathError, UserError
from loop_core.processes import LOCK_NAME, FolderBusy, out_lock

from loop_core.kit.testing import make_toy_dataset

LOOP = Path(sys.executable).parent / "loop"

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="fcntl.flock (POSIX)")


def _holder(out: Path) -> subprocess.Popen:
    """Another process holding ``out``'s lock (as a running ``loop label`` would)."""
    script = ("import sys, time\n"
              "from loop_core.processes import out_lock\n"
              f"with out_lock({str(out)!r}, 'label'):\n"
              "    print('locked', flush=True)\n"
              "    time.sleep(300)\n")
    holder = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_a_second_lock_on_one_folder_is_refused_and_released_by_a_kill(tmp_path):
    out = tmp_path / "out"
    holder = _holder(out)
    try:
        with pytest.raises(FolderBusy) as err:
            with out_lock(out, "train"):
                pass
        text = str(err.value)
        assert isinstance(err.value, UserError) and "\n" not in text
        assert str(out) in text and f"pid {holder.pid}, loop label" in text
        assert "wait for it to end" in text and "another out=" in text
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # no clean-up runs: the kernel drops the lock
        holder.wait()
    with out_lock(out, "train") as path:
        assert path == out / LOCK_NAME
        assert path.read_text().split()[0] == str(os.getpid())
    with out_lock(out, "train"):  # released at the end of the block
        pass


def test_the_lock_is_taken_in_one_process_once(tmp_path):
    with out_lock(tmp_path, "compare"):
        with pytest.raises(FolderBusy, match="pid"):
            with out_lock(tmp_path, "compare"):
                pass


def test_a_linked_lock_file_is_refused_and_not_written_through(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(outside)
    with pytest.raises(PathError, match="symbolic link"):
        with out_lock(out, "label"):
            pass
    assert outside.read_text() == "keep"


def test_label_train_and_compare_refuse_a_folder_another_command_writes(tmp_path):
    """Two commands on one ``out``: the second is one line naming the folder, the first one's
    pid and the fix, exit status 2, and writes nothing there."""
    make_toy_dataset(tmp_path / "toy", scenes=2, frames=4, layout="pair")
    out = tmp_path / "out"
    holder = _holder(out)
    try:
        runs = {
            "label": [f"video={tmp_path / 'toy'}", f"first={tmp_path / 'toy'}", f"out={out}"],
            "train": [f"dataset.root={tmp_path / 'toy'}", "train=smoke", f"out={out}"],
            "compare": [f"out={out}", f"dataset.root={tmp_path / 'toy'}"],
        }
        for command, args in runs.items():
            run = subprocess.run([str(LOOP), command, *args], capture_output=True, text=True,
                                 timeout=300)
            said = (run.stdout + run.stderr).strip()
            assert run.returncode == 2, (command, said[-2000:])
            assert "Traceback" not in said, said[-2000:]
            line = [x for x in said.splitlines() if "in use" in x]
            assert len(line) == 1, (command, said[-2000:])
            assert line[0].startswith(f"loop {command}: out={out} is in use by another LOOP "
                                      f"command (pid {holder.pid}, loop label)"), line
            assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME], command
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()


def test_a_folder_the_lock_created_and_nothing_else_wrote_is_removed(tmp_path):
    """A command stopped before writing (a typo in ``video=``) leaves no ``out`` behind; a
    folder that existed, or that the command wrote into, keeps its lock file."""
    new = tmp_path / "new" / "out"
    with out_lock(new, "label"):
        assert (new / LOCK_NAME).is_file()
    assert not new.exists() and (tmp_path / "new").is_dir()
    with out_lock(new, "label"):
        (new / "dataset.yaml").write_text("x")
    assert sorted(p.name for p in new.iterdir()) == [LOCK_NAME, "dataset.yaml"]
    old = tmp_path / "old"
    old.mkdir()
    with out_lock(old, "train"):
        pass
    assert [p.name for p in old.iterdir()] == [LOCK_NAME]
