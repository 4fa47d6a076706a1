"""Resumable cells that know what they were computed from (``loop compare``'s bookkeeping).

A cell is one step of a long job (label the training scenes, train one model, evaluate one
method). When it finishes, ``<out>/cells/<name>.json`` records its result and its **inputs**: the
configuration it depends on (a plain dict; each cell kind lists its own keys, see
``loop_core.compare``) and the ids of the cells it reads. A rerun reuses a finished cell only when
its recorded inputs equal the new ones. Otherwise, by ``on_change``:

* ``stop``: the run stops and says which inputs differ and how to keep both (another ``out=``)
  or replace the old result (``rerun=[name]`` or ``on_change=recompute``);
* ``recompute``: the cell's old outputs are removed and it runs again;
* ``auto`` (default): ``stop`` for the cells whose outputs are costly to remake (trained models,
  labels), ``recompute`` for the others (evaluations).

A cell whose only changed inputs are the ids of upstream cells is recomputed whatever the policy:
those cells were recomputed in this run (by ``rerun=`` or a policy), and their consumers follow.
A cell that was started but not finished (``<name>.started.json``) is resumed only with the same
inputs; with other inputs the same policy applies to its partial outputs. "The same" is equal but
for the keys a cell declares as not changing its result (``Cells.run(ignore=...)``: a fixed amount
of training work's safety cap, ``train.time_budget_min``).

Keys that appear in the inputs (a new option of a config node) count as changes, so a cell made
before an option existed is not silently taken for one made with it (a code default is not always
the old behaviour: ``wrapper.pose.enabled`` defaults to true, and a model trained before the pose
stage has no templates); a cell kind that must not depend on a node's new options says so by
listing the keys it depends on instead of the node (training cells and the wrapper,
``loop_core.compare.TRAIN_WRAPPER_KEYS``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Callable, Iterable

from loop_core.errors import PathError
from loop_core.io import atomic_write_json, read_record

POLICIES = ("auto", "stop", "recompute")
#: Cell kinds whose outputs are costly to remake: ``on_change=auto`` stops rather than replace them.
COSTLY = ("labels", "stitched", "train")
UPSTREAM = "upstream"  # the inputs key holding ``{cell name: cell id}`` of the cells read
#: The keys whose values the cells of ``loop compare`` read back as files they wrote.
PATH_KEYS = ("checkpoint", "results", "dataset")


def link_error(out: Path, link: Path, out_hint: str | None = None) -> PathError:
    """The one-line refusal of a symbolic link found inside the output folder ``out``."""
    try:
        target = f" (to {os.readlink(link)})"
    except OSError:
        target = ""
    return PathError(
        f"{link} is a symbolic link{target}: LOOP never deletes or writes through a link inside "
        f"its output folder {out}; remove the link (rm {link}) or give this run another folder "
        f"(out={out_hint or out}_2, or any new path)")


def refuse_links(out: Path, paths: Iterable[Path], out_hint: str | None = None) -> None:
    """Raise :class:`PathError` when a folder or file between ``out`` (itself may be a link: the
    user's choice) and one of ``paths`` is a symbolic link: deleting or writing ``path`` would
    reach outside ``out``. A path outside ``out`` is not checked here."""
    out = Path(out)
    base = Path(os.path.abspath(out))  # one spelling for both (no link is resolved)
    for path in paths:
        try:
            parts = Path(os.path.abspath(path)).relative_to(base).parts
        except ValueError:
            continue
        here = out
        for part in parts:
            here = here / part
            if here.is_symlink():
                raise link_error(out, here, out_hint)
            if not here.exists():
                break


def refuse_links_inside(out: Path, allowed: Iterable[str] = (), out_hint: str | None = None) -> None:
    """Raise :class:`PathError` for the first symbolic link anywhere under ``out`` (to a folder:
    a rerun would delete or write there; to a file: it would be read into the results), but for
    the entries of the folders in ``allowed`` (relative to ``out``): LOOP's own links, only read."""
    out = Path(out)
    if not out.is_dir():
        return
    allowed = {Path(a) for a in allowed}
    for top, dirs, files in os.walk(out):
        here = Path(top)
        if here.relative_to(out) not in allowed:
            for name in sorted(dirs + files):
                if (here / name).is_symlink():
                    raise link_error(out, here / name, out_hint)
        dirs[:] = [d for d in dirs if not (here / d).is_symlink()]


class StaleCell(SystemExit):
    """A finished (or started) cell was made from other inputs; the message says what to do."""


def digest(value) -> str:
    """A short stable hash of a JSON-able value (key order does not matter)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.blake2b(text.encode(), digest_size=10).hexdigest()


def file_digest(paths: Iterable[Path], h=None) -> str:
    """Hash of the bytes of ``paths`` in order (a missing file hashes as its name)."""
    h = h or hashlib.blake2b(digest_size=10)
    for path in paths:
        path = Path(path)
        h.update(path.name.encode())
        if path.is_file():
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 20):
                    h.update(chunk)
        else:
            h.update(b"<missing>")
    return h.hexdigest()


def scene_fingerprint(dataset, name: str) -> str:
    """Hash of one scene's content: its labels (every frame's record) and its images' bytes."""
    scene = dataset.scene(name)
    h = hashlib.blake2b(digest_size=10)
    h.update(json.dumps(scene.meta, sort_keys=True, default=str).encode())
    for frame in scene.frames:
        h.update(json.dumps([frame.image, frame.obb.round(6).tolist(), frame.cls.tolist(),
                             frame.visibility.round(6).tolist()]).encode())
    return file_digest((dataset.root / f.image for f in scene.frames), h)


def dataset_fingerprint(dataset, scenes: Iterable[str] | None = None) -> dict:
    """``{"classes": hash of the class table, "scenes": {name: content hash}}``."""
    names = [s.name for s in dataset.scenes] if scenes is None else list(scenes)
    classes = [{k: getattr(c, k) for k in ("name", "ratio", "symmetry", "textured")}
               for c in dataset.classes]
    return {"classes": digest(classes), "scenes": {n: scene_fingerprint(dataset, n) for n in names}}


def flatten(value, prefix: str = "") -> dict:
    """``{"a.b": leaf}`` of nested dicts (lists are leaves)."""
    if isinstance(value, dict) and value:
        out = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: value}


def same_inputs(old: dict | None, new: dict, ignored: frozenset = frozenset()) -> bool:
    """Whether a cell recorded with ``old`` inputs holds for ``new`` ones: equal but for the
    dotted keys in ``ignored`` (``None``, nothing recorded, never holds)."""
    if old is None:
        return False
    if old == new:
        return True
    return bool(ignored) and ({k: v for k, v in flatten(old).items() if k not in ignored}
                              == {k: v for k, v in flatten(new).items() if k not in ignored})


def differences(old: dict | None, new: dict, limit: int = 8) -> list[str]:
    """``key: old -> new`` lines of two input dicts (absent keys say so)."""
    if old is None:
        return ["(recorded before cells kept their inputs)"]
    a, b = flatten(old), flatten(new)
    lines = []
    for key in sorted(set(a) | set(b)):
        if a.get(key, KeyError) != b.get(key, KeyError):
            show = lambda d: "(absent)" if key not in d else json.dumps(d[key], default=str)  # noqa: E731
            lines.append(f"{key}: {show(a)} -> {show(b)}")
    if len(lines) > limit:
        lines = lines[:limit] + [f"... and {len(lines) - limit} more"]
    return lines


def only_upstream_changed(old: dict | None, new: dict) -> bool:
    if old is None:
        return False
    strip = lambda d: {k: v for k, v in d.items() if k != UPSTREAM}  # noqa: E731
    return strip(old) == strip(new) and old.get(UPSTREAM) != new.get(UPSTREAM)


class Cells:
    """Completion marks with inputs under ``<out>/cells/<name>.json``.

    :param rerun: cell names to recompute whatever they record.
    :param on_change: ``auto``, ``stop`` or ``recompute`` (module docstring).
    :param out_hint: how the user's run names its output folder, for the "keep both" advice.
    """

    def __init__(self, out: Path, rerun=(), log: Callable[[str], None] = print,
                 on_change: str = "auto", out_hint: str | None = None):
        if on_change not in POLICIES:
            raise SystemExit(f"on_change={on_change!r}; choose one of {', '.join(POLICIES)}")
        self.out = Path(out)
        self.dir = self.out / "cells"
        self.rerun = set(rerun or ())
        self.log = log
        self.on_change = on_change
        self.out_hint = out_hint or str(out)
        self.recomputed: list[str] = []
        code_version()  # the commit is read now, at the run's start: the code this process runs

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def started_path(self, name: str) -> Path:
        return self.dir / f"{name}.started.json"

    def load(self, name: str) -> dict | None:
        """The finished cell's record, its paths joined to ``out`` (``None``: not finished).

        A path a cell records is a file it wrote inside ``out``: one listed under ``"paths"``
        that is absolute or climbs out with ``..``, or a :data:`PATH_KEYS` value outside ``out``,
        is refused (:class:`PathError` naming the cell's file), never followed."""
        path = self.path(name)
        if not path.is_file():
            return None
        mark = read_record(path, f"remove it (the cell is computed again) or add rerun=[{name}]")
        listed = mark.get("paths", [])

        def refuse(what: str) -> PathError:
            return PathError(
                f"{path}: {what}; a cell records the files it wrote relative to its run folder "
                f"{self.out}: remove {path} (the cell is computed again) or add rerun=[{name}]")

        if not isinstance(listed, list) or not all(isinstance(k, str) for k in listed):
            raise refuse(f"its \"paths\" is {json.dumps(listed)[:80]}, not a list of its keys")
        for key in listed:  # recorded relative to <out>: the folder may move
            value = mark.get(key)
            if not isinstance(value, str) or not value:
                raise refuse(f"its {key} {json.dumps(value)[:80]} is not a path")
            if Path(value).is_absolute() or ".." in Path(value).parts:
                raise refuse(f"its {key} {value!r} is absolute or climbs out with '..'")
            mark[key] = str(self.out / value)
        root = self.out.resolve()
        for key in PATH_KEYS:  # older cells recorded them absolute: inside <out> or refused
            value = mark.get(key)
            if key in listed or not isinstance(value, str):
                continue
            if not Path(value).resolve().is_relative_to(root):  # relative: to the working folder
                raise refuse(f"its {key} {value!r} is not a file inside the run folder")
        return mark

    def _portable(self, result: dict) -> dict:
        """``result`` with its top-level paths inside ``<out>`` (absolute, or relative to the
        working folder) written relative to ``<out>``, their keys listed under ``"paths"``: a run
        folder moved or copied elsewhere still resumes (``load`` joins them to its ``out``)."""
        root, mark, keys = self.out.resolve(), dict(result), []
        for key, value in result.items():
            if key == "paths" or not isinstance(value, str) or not value or not Path(value).exists():
                continue  # only the paths of what the cell wrote (they exist now)
            try:
                mark[key] = Path(value).resolve().relative_to(root).as_posix()
            except ValueError:  # outside <out>: kept as it is
                continue
            keys.append(key)
        if keys:
            mark["paths"] = keys
        return mark

    def id(self, name: str) -> str | None:
        """The id of a finished cell (changes whenever it is recomputed)."""
        mark = self.load(name)
        return None if mark is None else mark.get("id")

    def _policy(self, kind: str) -> str:
        if self.on_change == "auto":
            return "stop" if kind in COSTLY else "recompute"
        return self.on_change

    def _stale(self, name: str, kind: str, old: dict | None, inputs: dict, started: bool) -> None:
        """Decide about a cell recorded with other inputs: return to recompute, raise to stop."""
        what = "was started" if started else "was computed"
        diff = differences(old, inputs)
        if only_upstream_changed(old, inputs):
            self.log(f"[compare] {name}: the cells it reads were recomputed; recomputing it")
            return
        if self._policy(kind) == "recompute":
            self.log(f"[compare] {name}: {what} from other inputs ({'; '.join(diff)}); recomputing")
            return
        raise StaleCell(
            f"{name} in {self.out} {what} from other inputs than this run's:\n  "
            + "\n  ".join(diff)
            + f"\nTo keep both, give this run another folder (out={self.out_hint}_2, or any new path);"
            f" to replace the old {name}, add rerun=[{name}] (or on_change=recompute for every cell"
            f" that differs).")

    def run(self, name: str, fn: Callable[[], dict], inputs: dict | None = None,
            kind: str = "eval", outputs: Iterable[Path] = (), ignore: Iterable[str] = ()) -> dict:
        """The result of cell ``name``: reused when finished with the same ``inputs``, else
        computed by ``fn()`` (after removing ``outputs`` when they belong to other inputs).

        :param ignore: dotted input keys (``train.time_budget_min``) that do not change the
            result: a difference in them neither makes a finished cell stale (it is reused as
            recorded) nor restarts a started one (it is continued, its marker rewritten).
        """
        outputs = [Path(p) for p in outputs]
        # nothing is read, deleted or written through a link inside <out> (it would reach outside)
        refuse_links(self.out, [self.path(name), *outputs], self.out_hint)
        inputs = {} if inputs is None else json.loads(json.dumps(inputs, default=str))
        ignored = frozenset(ignore)
        fresh = name in self.rerun
        mark = None if fresh else self.load(name)  # a rerun cell's record is not read
        started = self.started_path(name)
        if mark is not None and not fresh:
            if same_inputs(mark.get("inputs"), inputs, ignored):
                self.log(f"[compare] {name}: done earlier with the same inputs, skipped "
                         f"(rerun=[{name}] to redo it)")
                return mark
            self._stale(name, kind, mark.get("inputs"), inputs, started=False)
            fresh = True
        elif started.is_file() and not fresh:
            old = read_record(started, f"remove it (the cell starts again) or add "
                                       f"rerun=[{name}]").get("inputs")
            if not same_inputs(old, inputs, ignored):
                self._stale(name, kind, old, inputs, started=True)
                fresh = True
        if fresh:
            self.recomputed.append(name)
            for stale in (*outputs, self.path(name), started):
                if stale.is_dir():
                    shutil.rmtree(stale)
                elif stale.exists():
                    stale.unlink()
        self.log(f"[compare] {name} ...")
        atomic_write_json(started, {"cell": name, "kind": kind, "inputs": inputs,
                                    "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
        start = time.perf_counter()
        result = fn()
        result = {**result, "cell": name, "kind": kind, "id": uuid.uuid4().hex[:12],
                  "seconds": round(time.perf_counter() - start, 1), "inputs": inputs,
                  "code": code_version(), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        atomic_write_json(self.path(name), self._portable(result))
        started.unlink(missing_ok=True)
        return self.load(name)


_CODE: dict | None = None


def code_version() -> dict:
    """``{"loop_core": version, "git": commit[+dirty]}``: recorded in every cell, for the record.

    Commits are recorded, not compared (a rerun after an update reuses the cells; ``rerun=`` redoes
    them); the versions that change results (the detector plugin's, the core's) are inputs of the
    cells they affect.
    """
    global _CODE
    if _CODE is None:
        import subprocess

        import loop_core

        git = None
        try:
            root = Path(loop_core.__file__).resolve().parents[1]
            sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True, timeout=10)
            if sha.returncode == 0:
                dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "-uno"],
                                       capture_output=True, text=True, timeout=10).stdout.strip()
                git = sha.stdout.strip() + ("+dirty" if dirty else "")
        except (OSError, subprocess.SubprocessError):
            pass
        _CODE = {"loop_core": loop_core.__version__, "git": git}
    return _CODE
