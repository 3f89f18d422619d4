"""The output contract: granjax never deletes or overwrites a file it did not write.

``--out DIR`` (symlinks resolved first) may be

* a path that does not exist yet (it is created, with missing parent folders),
* an empty folder,
* a folder that holds an earlier granjax result: every entry is listed in the
  :data:`MANIFEST` granjax wrote there (or, for results written before manifests existed, the
  folder holds ``result.json`` with granjax's ``format`` key and nothing but ``.json``, ``.csv``
  and ``.png`` files). That result is replaced whole.

Anything else (a file, a folder with other files, an unwritable place) is an
:class:`~granjax.OutputError` (exit 2) raised *before* any fitting, and nothing is touched.

Writes are atomic: the files go to a fresh temporary folder beside ``DIR`` that is swapped in by
renames only when every file is complete; an interrupted or failed run leaves ``DIR`` as it was.
Concurrent runs into one folder are serialised at the swap by an exclusive ``flock`` on the
parent folder (and the state is checked again under it): every run ends with one complete result
and no error, the last one to finish winning.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path

from .._errors import OutputError
from .._signals import COMMIT_LOCK, register, unregister
from .._text import safe

__all__ = ["MANIFEST", "RESULT_FORMAT", "check_output_dir", "write_output_dir"]

MANIFEST = ".granjax-manifest.json"
RESULT_FORMAT = "granjax-result/"
_LEGACY_SUFFIXES = (".json", ".csv", ".png")


def _resolve(out) -> Path:
    return Path(os.path.realpath(os.path.expanduser(os.fspath(out))))


def _hint() -> str:
    return ("granjax writes only into a new folder, an empty folder or one that holds an earlier "
            "granjax result; give --out another folder")


def _state(target: Path, shown: str) -> str:
    """``"absent"``, ``"empty"`` or ``"granjax"``; OutputError for anything granjax may not touch."""
    try:
        st = os.stat(target)
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file: see check_output_dir
        return "absent"
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be used: {safe(exc.strerror)}.") from None
    if not os.path.isdir(target):
        raise OutputError(f"Output path {shown} is an existing file, not a folder; it was left "
                          f"untouched. {_hint()}.")
    del st
    try:
        entries = sorted(os.listdir(target))
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be read: {safe(exc.strerror)}.") from None
    if not entries:
        return "empty"
    manifest = target / MANIFEST
    if manifest.is_file() and not manifest.is_symlink():
        try:
            listed = set(json.loads(manifest.read_text("utf-8"))["files"])
        except (OSError, ValueError, KeyError, TypeError):
            listed = None
        if listed is not None:
            foreign = [e for e in entries if e != MANIFEST and e not in listed]
            if not foreign:
                return "granjax"
            raise OutputError(f"Output folder {shown} holds an earlier granjax result and also "
                              f"files granjax did not write ({', '.join(safe(e) for e in foreign[:5])}"
                              f"{', ...' if len(foreign) > 5 else ''}); nothing was changed. {_hint()} "
                              "or move those files out.")
    if _legacy_result(target, entries):
        return "granjax"
    raise OutputError(f"Output folder {shown} already holds files that granjax did not write "
                      f"({', '.join(safe(e) for e in entries[:5])}{', ...' if len(entries) > 5 else ''}); "
                      f"nothing was changed. {_hint()}.")


def _legacy_result(target: Path, entries) -> bool:
    """A result folder of granjax before manifests: result.json with the format key and only
    regular .json/.csv/.png files."""
    res = target / "result.json"
    if "result.json" not in entries or res.is_symlink() or not res.is_file():
        return False
    try:
        fmt = json.loads(res.read_text("utf-8")).get("format", "")
    except (OSError, ValueError, AttributeError):
        return False
    if not str(fmt).startswith(RESULT_FORMAT):
        return False
    for e in entries:
        p = target / e
        if p.is_symlink() or not p.is_file() or not e.endswith(_LEGACY_SUFFIXES):
            return False
    return True


def check_output_dir(out) -> Path:
    """The resolved output folder, if granjax may write there (else OutputError, nothing touched).

    Called before fitting, so that a user learns at once that ``--out`` is wrong."""
    shown = safe(out, 200)
    target = _resolve(out)
    _state(target, shown)
    parent = target.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not os.path.isdir(probe):
        raise OutputError(f"Output folder {shown} cannot be created: {safe(probe)} is a file.")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"Output folder {shown} cannot be written: no permission to write in "
                          f"{safe(probe, 200)}.")
    return target


@contextlib.contextmanager
def _parent_lock(parent: Path):
    fd = os.open(parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _write_manifest(tmp: Path) -> None:
    files = sorted(e for e in os.listdir(tmp) if e != MANIFEST)
    (tmp / MANIFEST).write_text(json.dumps({"format": RESULT_FORMAT + "1", "files": files}, indent=1) + "\n",
                                encoding="utf-8")


def write_output_dir(out, fill) -> Path:
    """Create ``out`` holding exactly the files ``fill(tmp_dir)`` writes, all or nothing.

    Follows the contract of the module docstring; returns the resolved folder."""
    shown = safe(out, 200)
    target = check_output_dir(out)
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.granjax-tmp-", dir=parent))
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be created: {safe(exc.strerror or exc)}.") from None
    register(tmp)
    try:
        fill(tmp)
        _write_manifest(tmp)
        os.chmod(tmp, 0o755)
        with COMMIT_LOCK, _parent_lock(parent):
            state = _state(target, shown)
            if state == "absent":
                os.rename(tmp, target)
            elif state == "empty" and Path.cwd().resolve() != target:
                os.replace(tmp, target)  # rename(2) replaces an empty folder
            elif state == "empty":  # the working folder itself: move the files in, manifest last
                names = sorted(os.listdir(tmp), key=lambda e: e == MANIFEST)
                for e in names:
                    os.replace(tmp / e, target / e)
                os.rmdir(tmp)
            else:
                old = Path(tempfile.mkdtemp(prefix=f".{target.name}.granjax-old-", dir=parent))
                os.rmdir(old)
                register(old)
                os.rename(target, old)
                try:
                    os.rename(tmp, target)
                except BaseException:
                    os.rename(old, target)
                    raise
                shutil.rmtree(old, ignore_errors=True)
                unregister(old)
    except OutputError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(f"Output folder {shown} could not be written: {safe(exc.strerror or exc)}; "
                          "nothing was changed.") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        unregister(tmp)
    return target
