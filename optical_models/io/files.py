"""The one atomic writer, and the run metadata every results file carries.

``atomic_write(path, write)`` calls ``write(tmp)`` on a temporary file in the
target's folder, checks that something was written, forces it to disk, and
renames it over ``path``. A failure at any point (including a full disk that
a library swallowed and left an empty file behind) leaves no file and no
temporary behind; an empty result raises ``InputError`` naming the path, an
OS error propagates as it is.
"""
import datetime
import os
import pathlib
import platform
import subprocess
import tempfile

from optical_models.errors import InputError

ROOT = pathlib.Path(__file__).resolve().parents[2]


def atomic_write(path, write):
    """Write ``path`` through ``write(tmp_path)``, all or nothing; returns ``path``."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp)
    try:
        write(tmp)
        if tmp.stat().st_size == 0:
            raise InputError("%s: nothing was written (is the disk full?)" % path)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_text(path, text):
    """``atomic_write`` of a text (a newline is added when missing)."""
    text = text if text.endswith("\n") else text + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def run_metadata(**extra):
    """Machine, CPUs, date, load, Mitsuba variant and the committed commit (``-dirty`` when the tree differs)."""
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    try:
        import mitsuba as mi
        variant = mi.variant()
    except ImportError:
        variant = None
    return dict({"machine": "%s / %s" % (platform.platform(), platform.processor() or platform.machine()),
                 "cpus": os.cpu_count(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
                 "git_commit": commit + ("-dirty" if dirty else ""), "variant": variant,
                 "loadavg_start": list(os.getloadavg())}, **extra)
