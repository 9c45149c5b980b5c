"""pointsieve-dask: a sharded `pointsieve denoise` on a Dask cluster.

    pointsieve-dask --scheduler local:N|ADDRESS [--shard-points N] [--shared DIR]
                    denoise INPUT... -o OUTPUT [denoise options]

The binary does the work (`pointsieve plan`, `shard`, `merge`, `write`); this module
only schedules its steps as Dask tasks. Every step is idempotent (it rewrites only its
own files in the shared folder), so a task lost with its worker is simply run again
(`retries`), and the output bytes equal those of `pointsieve denoise`.

When every shard can run at once (no more shards than worker threads: by default the
plan cuts one shard per thread), each shard is one task, `shard --follow`: it waits for
each global reduction in the shared folder (the last shard to write its partial merges
it) and goes on through every pass, so nothing is computed twice. Otherwise (more shards
than threads, or `--replay`) a step that reaches a reduction whose global value is not
merged yet exits with status 3 ("needs merge: pass P key K"): once every shard of the
pass has written its partial, the driver runs `merge --key K` and runs those steps again
(a replay).

The command is found on each machine (the client for `plan`, each worker for its steps):
POINTSIEVE_BIN, else `pointsieve` on PATH, else the package's own command line, `python
-m pointsieve.cli` (the binary's code compiled into the native module): a worker with
only the package installed runs the steps. Inputs, outputs and the shared folder must be
at the same paths on every worker. This module itself does not import the native module
(the steps run in child processes).
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

EXIT_NEEDS_MERGE = 3
# A scheduler without workers would leave every task pending for ever.
WORKER_TIMEOUT_ENV = "POINTSIEVE_DASK_WORKER_TIMEOUT"
DEFAULT_WORKER_TIMEOUT = 120.0


class Refused(Exception):
    """The command cannot run as given (exit 2, before any work)."""


class StepFailed(Exception):
    """A step failed in a way that may pass on a retry (I/O, a lost file)."""


def _module_command():
    """`python -m pointsieve.cli` with this machine's Python, when the package beside this
    driver has its native module (which carries the binary's code); else None."""
    import importlib.util

    try:
        found = importlib.util.find_spec("pointsieve._native") is not None
    except (ImportError, ValueError):
        found = False
    return [sys.executable, "-m", "pointsieve.cli"] if found else None


def _binary(fallback=None):
    """The pointsieve command on this machine, as an argv prefix: POINTSIEVE_BIN, else
    `pointsieve` on PATH, else the client's binary `fallback` when this machine has it,
    else the package's own command line (`_module_command`)."""
    b = os.environ.get("POINTSIEVE_BIN") or shutil.which("pointsieve")
    if b:
        return [b]
    if fallback and len(fallback) == 1 and os.path.isfile(fallback[0]):
        return list(fallback)
    cmd = _module_command()
    if cmd is None:
        raise StepFailed("pointsieve command not found: install the package with its native "
                         "module (pip install ./python), put the binary on PATH or set "
                         "POINTSIEVE_BIN")
    return cmd


def _maybe_kill_self(argv):
    """Test hook: with POINTSIEVE_DASK_KILL_FLAG naming an existing file, the first shard
    step to claim it kills its own worker process while the step runs."""
    flag = os.environ.get("POINTSIEVE_DASK_KILL_FLAG")
    if not flag or argv[0] != "shard":
        return None
    try:
        os.rename(flag, flag + ".claimed")
    except OSError:
        return None
    return True


def _die_with_parent():
    """In the child, before exec: SIGTERM when the worker that started it dies (a step
    left behind by a killed worker would otherwise wait for merges until its timeout)."""
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the step's own timeout ends it
        pass


def run_step(fallback_bin, argv):
    """One step of the binary on a worker. Returns ("ok", summary), ("needs", key) or
    ("error", message) for failures that a retry cannot fix (bad input, exit 2);
    raises StepFailed for the others, so that Dask retries them. The summary gets the
    step's CPU seconds ("cpu")."""
    b = _binary(fallback_bin)
    pre = _die_with_parent if sys.platform.startswith("linux") else None
    if _maybe_kill_self(argv):
        child = subprocess.Popen([*b, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 preexec_fn=pre)
        time.sleep(0.05)
        # The worker dies in the middle of its step (the child may finish or not).
        os.kill(os.getpid(), signal.SIGKILL)
        child.wait()
    p = subprocess.Popen([*b, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=pre)
    out, err = p.communicate()
    err = err.strip()
    cpu = _child_cpu()
    if p.returncode == 0:
        out = out.strip()
        summary = json.loads(out) if out.startswith("{") else {}
        summary["cpu"] = cpu
        return ("ok", summary)
    if p.returncode == EXIT_NEEDS_MERGE:
        return ("needs", err.rsplit(" key ", 1)[-1], cpu)
    msg = f"pointsieve {' '.join(argv)}: exit {p.returncode}: {err}"
    if p.returncode == 2:
        return ("error", msg)
    raise StepFailed(msg)


_cpu_seen = [0.0]


def _child_cpu():
    """CPU seconds of the children this process waited for since the last call (one
    step at a time per worker thread: the workers are single-threaded)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = r.ru_utime + r.ru_stime
    d, _cpu_seen[0] = total - _cpu_seen[0], total
    return d


class Progress:
    """One terminal line, rewritten on a terminal; plain lines otherwise."""

    def __init__(self, quiet):
        self.quiet = quiet
        self.tty = sys.stderr.isatty()

    def show(self, text, final=False):
        if self.quiet:
            return
        if self.tty:
            sys.stderr.write("\r\033[K" + text + ("\n" if final else ""))
        elif final:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()


def _parse(argv):
    ap = argparse.ArgumentParser(
        prog="pointsieve-dask",
        description="Run `pointsieve denoise` sharded on a Dask cluster (same output bytes).",
    )
    ap.add_argument("--scheduler", required=True,
                    help="local:N (a LocalCluster of N single-threaded workers) or a scheduler address")
    ap.add_argument("--shard-points", type=int, default=None,
                    help="core points per shard (default: from --memory, see `pointsieve plan --help`)")
    ap.add_argument("--shared", default=None,
                    help="folder every worker sees, for the run's files (default: a new folder beside the output)")
    ap.add_argument("--keep-shared", action="store_true", help="keep the shared folder after the run")
    ap.add_argument("--resume", action="store_true",
                    help="reuse the plan already in --shared (steps are idempotent)")
    ap.add_argument("--retries", type=int, default=3, help="retries of a task [default: 3]")
    ap.add_argument("--replay", action="store_true",
                    help="run every step round by round (exit 3, merge, run again) even when "
                         "every shard could run at once")
    ap.add_argument("--worker-timeout", type=float, default=None,
                    help="seconds to wait for the scheduler's first worker before giving up "
                         f"[default: ${WORKER_TIMEOUT_ENV} or {DEFAULT_WORKER_TIMEOUT:g}]")
    ap.add_argument("--quiet", action="store_true", help="no progress on the terminal")
    ap.add_argument("command", choices=["denoise"])
    ap.add_argument("args", nargs=argparse.REMAINDER, help="the denoise inputs and options")
    return ap.parse_args(argv)


def _output_of(args):
    for i, a in enumerate(args):
        if a in ("-o", "--output") and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--output="):
            return a.split("=", 1)[1]
    return None


def _local_workers(scheduler):
    """N of `local:N`, None for a scheduler address; Refused for a `local:` that can never
    run a task (no number, or fewer than one worker)."""
    if not scheduler.startswith("local:"):
        if not scheduler.strip():
            raise Refused("--scheduler: empty (give local:N or a scheduler address)")
        return None
    n = scheduler.split(":", 1)[1]
    try:
        n = int(n)
    except ValueError:
        raise Refused(f"--scheduler {scheduler}: N of local:N must be a whole number of workers") from None
    if n < 1:
        raise Refused(f"--scheduler {scheduler}: a cluster of {n} workers can never run a task "
                      "(give local:1 or more)")
    return n


def _worker_timeout(opts):
    if opts.worker_timeout is not None:
        t, what = opts.worker_timeout, "--worker-timeout"
    else:
        raw = os.environ.get(WORKER_TIMEOUT_ENV)
        if raw is None:
            return DEFAULT_WORKER_TIMEOUT
        what = WORKER_TIMEOUT_ENV
        try:
            t = float(raw)
        except ValueError:
            raise Refused(f"{what}={raw!r}: not a number of seconds") from None
    if not t > 0:
        raise Refused(f"{what} {t:g}: give a number of seconds above 0")
    return t


def _client(scheduler, timeout):
    from dask.distributed import Client, LocalCluster

    n = _local_workers(scheduler)
    if n is not None:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0")
        return Client(cluster), cluster
    client = Client(scheduler, timeout=timeout)
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception:  # distributed raises its own TimeoutError
        client.close()
        raise StepFailed(
            f"scheduler {scheduler} has no worker after {timeout:g} s (start workers, or wait "
            f"longer with --worker-timeout or {WORKER_TIMEOUT_ENV})") from None
    return client, None


# The lock file in a driver's own shared folder, held for the driver's whole life. Its
# name is one the binary's steps take for a temporary file (never read, never refused).
OWNER_LOCK = ".driver.pointsieve-lock.tmp"


def _own_folder(parent):
    """A new `.pointsieve-dask-XXXX` folder in `parent` and the open file holding its lock
    (see `_sweep_own_folders`)."""
    import fcntl

    for _ in range(100):
        d = tempfile.mkdtemp(prefix=".pointsieve-dask-", dir=parent)
        path = os.path.join(d, OWNER_LOCK)
        try:
            f = open(path, "x")
        except (FileExistsError, FileNotFoundError):
            continue  # taken by a sweep between the mkdtemp and the lock
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            st, now = os.fstat(f.fileno()), os.stat(path)
        except OSError:
            f.close()
            continue
        if (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino):
            return d, f
        f.close()
    raise StepFailed(f"{parent}: cannot make a shared folder for the run")


def _sweep_own_folders(parent):
    """Removes the `.pointsieve-dask-XXXX` folders in `parent` that a killed driver left
    (SIGKILL, power): those whose lock nobody holds. A live driver holds its folder's lock
    (seen across PID namespaces, unlike a PID); a folder without a lock file is left alone."""
    import fcntl

    try:
        names = os.listdir(parent)
    except OSError:
        return
    for name in names:
        d = os.path.join(parent, name)
        if not name.startswith(".pointsieve-dask-") or os.path.islink(d) or not os.path.isdir(d):
            continue
        try:
            f = open(os.path.join(d, OWNER_LOCK), "r+")
        except OSError:
            continue
        with f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # a live driver's
            shutil.rmtree(d, ignore_errors=True)
            sys.stderr.write(f"pointsieve-dask: removed {d}, left by a driver that is gone\n")


def drive(opts, progress):
    """Runs the whole sharded denoise; returns (exit code, statistics)."""
    binary = _binary()
    # Before any work: a scheduler that can never run a task, a resume of nothing.
    _local_workers(opts.scheduler)
    timeout = _worker_timeout(opts)
    if opts.resume and not opts.shared:
        raise Refused("--resume needs --shared (the folder of the run to resume)")
    args = list(opts.args)
    if "--threads" not in args:
        # Dask's workers are single-threaded: one core per step.
        args += ["--threads", "1"]
    out = _output_of(args)
    if opts.shared:
        shared = os.path.abspath(opts.shared)
        os.makedirs(shared, exist_ok=True)
        made = False
    else:
        parent = os.path.dirname(os.path.abspath(out)) if out and out != "-" else os.getcwd()
        if out and os.path.isdir(out):
            parent = os.path.abspath(out)
        _sweep_own_folders(parent)
        shared, lock = _own_folder(parent)
        made = True
    stats = {"steps": 0, "replays": 0, "widened": 0, "loaded": 0, "core": 0,
             "step_seconds": 0.0, "step_cpu": 0.0, "merge_seconds": 0.0, "merges": 0}
    t0 = time.time()
    client = cluster = None
    try:
        # The threads that run steps at once: a plan of that many shards lets every
        # shard follow the run (no replays). A scheduler's workers are counted before
        # the plan; a LocalCluster starts after it (a refused command starts nothing).
        slots = _local_workers(opts.scheduler)
        if slots is None:
            client, cluster = _client(opts.scheduler, timeout)
            slots = sum(client.nthreads().values())
        # With --resume, `plan --resume` keeps the folder's plan only if it is this
        # command's (the same arguments, inputs and outputs; inputs unchanged), and
        # refuses any other: an old plan is never replayed for a new command.
        cmd = [*binary, "plan", *args, "--shared", shared]
        if opts.shard_points:
            cmd += ["--shard-points", str(opts.shard_points)]
        else:
            cmd += ["--shards", str(_shards_of(shared, opts.resume) or slots)]
        if opts.resume:
            cmd += ["--resume"]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, err = p.communicate()
        stats["plan_cpu"] = _child_cpu()
        if p.returncode != 0:
            sys.stderr.write(err)
            return p.returncode, stats
        with open(os.path.join(shared, "plan.json")) as f:
            plan = json.load(f)
        nshards, ninputs = len(plan["shards"]), len(plan["inputs"])
        stats["plan_seconds"] = time.time() - t0
        stats["shards"] = nshards
        progress.show(f"plan: {plan['participating']} points in {nshards} shards", final=True)
        if client is None:
            client, cluster = _client(opts.scheduler, timeout)
        if nshards <= slots and not opts.replay:
            code = _follow(client, binary, shared, nshards, opts, progress, stats)
        else:
            code = _passes(client, binary, shared, nshards, opts, progress, stats)
        if code == 0:
            # A report, a plot or a map covers every output: one `write` of them all.
            inputs = None if plan.get("reports") else range(ninputs)
            code = _write(client, binary, shared, inputs, opts, progress, stats)
        stats["seconds"] = time.time() - t0
        stats["shared_bytes"] = sum(
            os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(shared) for f in fs)
        return code, stats
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        if made and not opts.keep_shared:
            shutil.rmtree(shared, ignore_errors=True)
        if made:
            lock.close()


def _shards_of(shared, resume):
    """The shard count of the plan being resumed (so that a resume on another number of
    workers is the same command), or None."""
    if not resume:
        return None
    try:
        with open(os.path.join(shared, "plan.json")) as f:
            return json.load(f).get("shards_asked") or None
    except (OSError, ValueError):
        return None


def _task(client, argv, binary, retries, key):
    return client.submit(run_step, binary, argv, key=key, retries=retries, pure=False)


def _tally(stats, val):
    stats["step_seconds"] += val.get("seconds", 0.0)
    stats["step_cpu"] += val.get("cpu", 0.0)
    stats["loaded"] += val.get("loaded", 0)
    stats["core"] += val.get("core", 0)
    stats["widened"] += val.get("attempts", 1) > val.get("passes", 1)
    # Following steps make the merges themselves (the last shard to arrive).
    stats["merge_seconds"] += val.get("merged", 0.0)


def _follow(client, binary, shared, nshards, opts, progress, stats):
    """Every shard at once, each one task through every pass (`shard --follow`)."""
    from dask.distributed import as_completed

    run_tag = os.path.basename(shared) + "-" + str(os.getpid())
    futs = [
        _task(client, ["shard", shared, "--shard", str(i), "--pass", "1", "--follow"], binary,
              opts.retries, f"follow-{run_tag}-s{i}")
        for i in range(nshards)
    ]
    done = 0
    for fut in as_completed(futs):
        r = fut.result()
        stats["steps"] += 1
        if r[0] == "error":
            sys.stderr.write(r[1] + "\n")
            return 2
        if r[0] != "ok":
            sys.stderr.write(f"a following shard step asked for a merge: {r[1]}\n")
            return 1
        _tally(stats, r[1])
        stats["passes"] = max(stats.get("passes", 0), r[1].get("passes", 0))
        done += 1
        progress.show(f"{done}/{nshards} shards done")
    progress.show(f"{stats.get('passes', 0)} passes on {nshards} shards", final=True)
    return 0


def _passes(client, binary, shared, nshards, opts, progress, stats):
    """Pass after pass, round after round: steps that stop at an unmerged reduction
    (exit 3) run again after the driver merged it."""
    from dask.distributed import as_completed

    run_tag = os.path.basename(shared) + "-" + str(os.getpid())
    pass_no = 1
    while True:
        todo = list(range(nshards))
        attempt = 0
        while todo:
            attempt += 1
            futs = [
                _task(client, ["shard", shared, "--shard", str(i), "--pass", str(pass_no)], binary,
                      opts.retries, f"shard-{run_tag}-p{pass_no}-s{i}-a{attempt}")
                for i in todo
            ]
            index = {f.key: i for f, i in zip(futs, todo)}
            needs, done = {}, 0
            for fut in as_completed(futs):
                r = fut.result()
                kind, val = r[0], r[1]
                stats["steps"] += 1
                if kind == "error":
                    sys.stderr.write(val + "\n")
                    return 2
                if kind == "needs":
                    stats["step_cpu"] += r[2]
                    needs.setdefault(val, []).append(index[fut.key])
                else:
                    _tally(stats, val)
                done += 1
                progress.show(f"pass {pass_no}: {done}/{len(todo)} shard steps (round {attempt})")
            if len(needs) > 1:
                sys.stderr.write(f"shards of pass {pass_no} ask for different merges: {sorted(needs)}\n")
                return 1
            todo = []
            for key, shards in needs.items():
                stats["replays"] += len(shards)
                t = time.time()
                r = _task(client, ["merge", shared, "--pass", str(pass_no), "--key", key],
                          binary, opts.retries, f"merge-{run_tag}-p{pass_no}-{key}").result()
                stats["merge_seconds"] += time.time() - t
                stats["merges"] += 1
                if r[0] != "ok":
                    sys.stderr.write(str(r[1]) + "\n")
                    return 2
                stats["step_cpu"] += r[1].get("cpu", 0.0)
                todo = sorted(shards)
        t = time.time()
        r = _task(client, ["merge", shared, "--pass", str(pass_no), "--key", "end"], binary,
                  opts.retries, f"merge-{run_tag}-p{pass_no}-end").result()
        stats["merge_seconds"] += time.time() - t
        stats["merges"] += 1
        if r[0] != "ok":
            sys.stderr.write(str(r[1]) + "\n")
            return 2
        end = r[1]
        stats["step_cpu"] += end.get("cpu", 0.0)
        progress.show(f"pass {pass_no}: removed {end['removed']}, {end['alive']} alive", final=True)
        stats["passes"] = pass_no
        if not end["next"]:
            break
        pass_no += 1
    return 0


def _write(client, binary, shared, inputs, opts, progress, stats):
    """One task per input: tiles are written in parallel, each committed when written;
    `inputs` None: one task writes every output with the report, plot and map."""
    run_tag = os.path.basename(shared) + "-" + str(os.getpid())
    if inputs is None:
        futs = [_task(client, ["write", shared], binary, opts.retries, f"write-{run_tag}")]
    else:
        futs = [_task(client, ["write", shared, "--input", str(j)], binary, opts.retries,
                      f"write-{run_tag}-{j}") for j in inputs]
    for r in client.gather(futs):
        if r[0] != "ok":
            sys.stderr.write(str(r[1]) + "\n")
            return 2
        stats["step_cpu"] += r[1].get("cpu", 0.0)
    progress.show("wrote the outputs", final=True)
    return 0


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the driver is, so that its cleanup runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv=None):
    """Console entry point (`pointsieve-dask`)."""
    opts = _parse(sys.argv[1:] if argv is None else argv)
    progress = Progress(opts.quiet or "-q" in opts.args or "--quiet" in opts.args)
    # SIGTERM unwinds like Ctrl-C, so the run's own shared folder is removed.
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # main() called from another thread than the main one
        previous = None
    try:
        code, stats = drive(opts, progress)
    except Refused as e:
        sys.stderr.write(f"pointsieve-dask: {e}\n")
        return 2
    except KeyboardInterrupt as e:
        what = "terminated" if isinstance(e, Terminated) else "interrupted"
        sys.stderr.write(f"\npointsieve-dask: {what}\n")
        return 143 if isinstance(e, Terminated) else 130
    except StepFailed as e:
        sys.stderr.write(f"pointsieve-dask: {e}\n")
        return 1
    except Exception as e:  # a task lost more often than Dask allows, a scheduler gone
        sys.stderr.write(f"pointsieve-dask: {type(e).__name__}: {e}\n")
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if code == 0 and not progress.quiet:
        sys.stderr.write("pointsieve-dask: " + json.dumps(stats) + "\n")
    if os.environ.get("POINTSIEVE_DASK_STATS"):
        with open(os.environ["POINTSIEVE_DASK_STATS"], "w") as f:
            json.dump(stats, f)
    return code


if __name__ == "__main__":
    sys.exit(main())
