"""The hostile-input rerun of issue 16: every case, each in its own process and folder, checked
against the promise (a measurement, not a unit test; the cases are in ``hostile_cases``).

    .venv/bin/python -m benchmarks.hostile [-j 2] [-k SUBSTRING] [--timeout 60] [--no-write]

Each case runs the real CLI (``.venv/bin/optical-models``) or a small Python API snippet in a
fresh temporary folder (umask 022), at 16x16 pixels, 1 spp and 8^3-32^3 volumes, under a
wall-clock timeout, with its peak RSS read from ``os.wait4``'s rusage. The promise, checked
for every case:

* bad input (``expect="bad"``): exit 2, exactly one stderr line without "Traceback", naming
  the case's fragments (file, field, value); no file or folder created or changed;
* success (``"ok"``): exit 0, every expected output present, complete and valid (EXR/PNG
  re-read by Mitsuba's scalar Bitmap, finite; JSON parsed), mode 0644 (the umask), and
  nothing else created; ``"either"``: one of the two, when both are honest answers;
* ``"sigint"``: SIGINT sent ``sigint_after`` s into the run: exit 130 within
  ``SIGINT_LIMIT_S``, nothing written;
* always: no timeout (a hang), peak RSS under 2 GiB, exit 1 never (no internal faults here).

Prints a table, writes ``benchmarks/results/hostile.json`` (``write_results``) and exits 1
when any case breaks the promise.
"""
import argparse
import concurrent.futures as cf
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from benchmarks.common import write_results
from benchmarks.hostile_cases import ROOT, build_cases

RSS_LIMIT_MB = 2048
SIGINT_LIMIT_S = 2.0
EXIT_LIMIT_S = 5.0     # after the timeout's SIGKILL


def snapshot(folder):
    """{relative path: (kind, size, mtime_ns, mode)} of everything under ``folder`` (no links followed)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames + filenames:
            p = os.path.join(dirpath, name)
            try:
                st = os.lstat(p)
            except OSError:
                continue
            kind = "dir" if os.path.isdir(p) and not os.path.islink(p) else "file"
            out[os.path.relpath(p, folder)] = (kind, st.st_size, st.st_mtime_ns, st.st_mode & 0o7777)
    return out


def run_process(argv, cwd, timeout, sigint_after=None):
    """(exit code, wall s, peak RSS MB, timed out, SIGINT-to-exit s or None); stdout/err in cwd/../log."""
    log = pathlib.Path(cwd).parent / (pathlib.Path(cwd).name + ".log")
    log.mkdir(exist_ok=True)
    with open(log / "stdout", "wb") as out, open(log / "stderr", "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, cwd=cwd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                start_new_session=True, preexec_fn=_child)
        sent, killed, status, usage = None, False, None, None
        while status is None:
            pid, st, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                status, usage = st, ru
                break
            now = time.perf_counter() - t0
            if sigint_after is not None and sent is None and now >= sigint_after:
                os.killpg(proc.pid, signal.SIGINT)
                sent = time.perf_counter()
            if now > timeout and not killed:
                os.killpg(proc.pid, signal.SIGKILL)
                killed = True
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
    reaction = None if sent is None else time.perf_counter() - sent
    return proc.returncode, wall, usage.ru_maxrss / 1024.0, killed, reaction


def valid_output(path):
    """None when ``path`` is a complete, valid output (image re-read and finite, JSON parsed), else why not."""
    import numpy as np
    suffix = path.suffix.lower()
    try:
        if suffix in (".exr", ".png"):
            import mitsuba as mi
            if mi.variant() is None:
                mi.set_variant("scalar_rgb")
            image = np.array(mi.Bitmap(str(path)), np.float64)
            if image.size == 0:
                return "empty image"
            if not np.isfinite(image).all():
                return "%d non-finite values" % int((~np.isfinite(image)).sum())
        elif suffix == ".json":
            json.loads(path.read_text())
        elif path.stat().st_size == 0:
            return "empty file"
    except Exception as e:   # noqa: BLE001 (any reader failure is an invalid file)
        return "does not read back: %s" % (str(e).splitlines() or [type(e).__name__])[0]
    return None


def _child():
    """In the child before exec: the umask, and SIGINT's default action (a background shell ignores
    SIGINT, and Python installs its KeyboardInterrupt handler only where SIGINT is not ignored)."""
    os.umask(0o022)
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def judge(case, rc, lines, stderr, before, after, folder, timed_out, rss, reaction, timeout):
    """The broken promises (a list of short strings; empty when the case keeps the promise)."""
    broken = []
    if timed_out:
        broken.append("hang: killed after %g s" % timeout)
    if rss > RSS_LIMIT_MB:
        broken.append("memory: peak RSS %.0f MB" % rss)
    if rc == 1:
        broken.append("exit 1 (internal error)")
    new = sorted(k for k in after if after[k] != before.get(k) and (after[k][0] == "file" or k not in before))
    refused = rc == 2 and len(lines) == 1 and "Traceback" not in stderr
    succeeded = rc == 0 and "Traceback" not in stderr
    expect = case.expect
    if expect == "either":
        expect = "ok" if rc == 0 else "bad"
    if expect == "bad":
        if not refused:
            broken.append("not a one-line refusal (exit %s, %d stderr lines%s)"
                          % (rc, len(lines), ", traceback" if "Traceback" in stderr else ""))
        missing = [f for f in case.frag if not any(f in line for line in lines[:1])]
        if refused and missing:
            broken.append("message does not name %s" % ", ".join(map(repr, missing)))
        keep = [k for k in new if case.partial_ok and after[k][0] == "file" and valid_output(folder / k) is None]
        wrong = [k for k in new if k not in keep]
        if wrong:
            broken.append("files created or changed: %s" % ", ".join(wrong[:4]))
    elif expect == "sigint":
        if rc != 130:
            broken.append("exit %s after SIGINT, not 130" % rc)
        if reaction is not None and reaction > SIGINT_LIMIT_S:
            broken.append("SIGINT took %.1f s to exit" % reaction)
        if new:
            broken.append("files written after SIGINT: %s" % ", ".join(new[:4]))
    else:
        if not succeeded:
            broken.append("did not succeed (exit %s)%s" % (rc, ": " + lines[-1][:160] if lines else ""))
        for name in case.outputs:
            if name not in after:
                if succeeded:
                    broken.append("output %s missing" % name)
                continue
            why = valid_output(folder / name)
            if why:
                broken.append("output %s: %s" % (name, why))
            elif after[name][3] != 0o644:
                broken.append("output %s has mode %o, not 0644 (umask 022)" % (name, after[name][3]))
        extra = [k for k in new if k not in case.outputs and not any(o.startswith(k + os.sep) for o in case.outputs)]
        if extra:
            broken.append("unexpected files: %s" % ", ".join(extra[:4]))
        if case.warn and not any(case.warn in line for line in lines):
            broken.append("no warning naming %r" % case.warn)
    return broken


def run_case(case, base, timeout):
    folder = pathlib.Path(tempfile.mkdtemp(prefix=case.id + ".", dir=base))
    record = dict(id=case.id, group=case.group, issue=case.issue, expect=case.expect, what=case.what)
    try:
        argv = case.setup(folder) if case.setup else None
        argv = argv or case.argv
        before = snapshot(folder)
        rc, wall, rss, timed_out, reaction = run_process(argv, folder, case.timeout or timeout, case.sigint_after)
        log = folder.parent / (folder.name + ".log")
        stderr = (log / "stderr").read_text(errors="replace")
        after = snapshot(folder)
        lines = [line for line in stderr.splitlines() if line.strip()]
        broken = judge(case, rc, lines, stderr, before, after, folder, timed_out, rss, reaction,
                       case.timeout or timeout)
        record.update(exit=rc, wall_s=round(wall, 2), peak_rss_mb=round(rss, 1), stderr=lines[:3],
                      sigint_reaction_s=None if reaction is None else round(reaction, 2),
                      broken=broken, ok=not broken)
    except Exception as e:   # noqa: BLE001 (a harness failure is reported as a broken case)
        record.update(broken=["harness: %s: %s" % (type(e).__name__, e)], ok=False)
    finally:
        if case.teardown:
            case.teardown(folder)
    return record


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-j", "--jobs", type=int, default=1)
    ap.add_argument("-k", default=None, help="only cases whose id contains this")
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/results/hostile.json")
    ap.add_argument("--keep", action="store_true", help="keep the case folders")
    args = ap.parse_args(argv)
    os.umask(0o022)
    cases = [c for c in build_cases() if args.k is None or args.k in c.id]
    ids = [c.id for c in cases]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    base = tempfile.mkdtemp(prefix="hostile.")
    t0 = time.perf_counter()
    serial = [c for c in cases if c.serial]
    with cf.ThreadPoolExecutor(max(1, args.jobs)) as pool:
        records = list(pool.map(lambda c: run_case(c, base, args.timeout), [c for c in cases if not c.serial]))
    records += [run_case(c, base, args.timeout) for c in serial]   # timing-sensitive: alone
    order = {c.id: i for i, c in enumerate(cases)}
    records.sort(key=lambda r: order[r["id"]])
    print("%-34s %-8s %4s %7s %8s  %s" % ("case", "expect", "exit", "wall s", "RSS MB", "result"))
    for r in records:
        print("%-34s %-8s %4s %7s %8s  %s" % (r["id"], r["expect"], r.get("exit", "-"), r.get("wall_s", "-"),
                                            r.get("peak_rss_mb", "-"), "ok" if r["ok"] else "; ".join(r["broken"])))
        if not r["ok"] and r.get("stderr"):
            print("%34s   stderr: %s" % ("", r["stderr"][0][:200]))
    failed = [r for r in records if not r["ok"]]
    issue = [r for r in records if r["issue"]]
    rss = max((r.get("peak_rss_mb", 0) for r in records), default=0)
    summary = dict(cases=len(records), passed=len(records) - len(failed), failed=len(failed),
                   issue_cases=len(issue), issue_passed=sum(r["ok"] for r in issue),
                   peak_rss_mb_max=rss, slowest_s=max((r.get("wall_s", 0) for r in records), default=0),
                   total_s=round(time.perf_counter() - t0, 1), jobs=args.jobs, timeout_s=args.timeout,
                   rss_limit_mb=RSS_LIMIT_MB, sigint_limit_s=SIGINT_LIMIT_S)
    print("%(cases)d cases (%(issue_cases)d listed in issue 16): %(passed)d keep the promise, %(failed)d break it; "
          "issue cases %(issue_passed)d/%(issue_cases)d; peak RSS max %(peak_rss_mb_max).0f MB; slowest "
          "%(slowest_s).1f s; %(total_s).0f s in all (-j %(jobs)d)" % summary)
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)
    if not args.no_write and args.k is None:
        print("wrote", write_results("hostile", dict(summary=summary, cases=records)))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
