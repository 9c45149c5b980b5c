"""pointsieve-dask on a LocalCluster of 3 workers: the output bytes equal `pointsieve
denoise` (SOR, the shift method at its adaptive default and with the paper's rule; one
input and four tiles; shards much smaller than the cloud; radius, --truth-class and a
.vpc with -o DIR; --mode smooth is refused), also
when a worker process is killed in the middle of a pass; stale/foreign files, an input
missing on the workers and a rerun over the same shared folder give a clear error or
the same bytes.

The binary: POINTSIEVE_BIN, else target/debug/pointsieve (what `cargo test` builds).
The driver is the installed console script `pointsieve-dask` beside this Python (the
package installed with `pip install ./python[test]`, as `.ci/run` does): missing, the
tests fail.
Run: python -m pytest python/tests/test_dask.py
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POINTSIEVE_BIN") or str(ROOT / "target" / "debug" / "pointsieve")


# POINTSIEVE_DASK: another driver command (a checkout's, run against an installed module).
DRIVER = os.environ.get("POINTSIEVE_DASK") or Path(sys.executable).parent / "pointsieve-dask"


def _env(**extra):
    env = dict(os.environ)
    env["POINTSIEVE_BIN"] = BIN
    env.update(extra)
    return env


def ps(*args):
    p = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)
    assert p.returncode == 0, f"pointsieve {args}: {p.stderr}"
    return p


def dask(*args, env=None):
    return subprocess.run(
        [str(DRIVER), "--scheduler", "local:3", *map(str, args)],
        capture_output=True, text=True, env=env or _env(), timeout=900)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    p = d / "scene.las"
    ps("synth", "scene", "-o", p, "--points", 20000, "--seed", 4)
    return p


@pytest.fixture(scope="module")
def tiles(tmp_path_factory, scene):
    """The scene cut into a 2 x 2 grid of tiles (laspy keeps every record's bytes)."""
    import laspy
    import numpy as np

    d = tmp_path_factory.mktemp("tiles")
    las = laspy.read(scene)
    mx, my = np.median(las.X), np.median(las.Y)
    paths = []
    for t in range(4):
        sel = ((las.X >= mx).astype(int) * 2 + (las.Y >= my).astype(int)) == t
        out = laspy.LasData(las.header)
        out.points = las.points[sel]
        p = d / f"tile{t}.las"
        out.write(p)
        paths.append(p)
    return paths


SOR = ["--method", "sor", "--passes", "2"]
SHIFT = ["--method", "shift", "--threshold", "paper", "--passes", "2"]
DEFAULT = []  # the shift method's adaptive rule: clusters, density and tail, plane rounds


@pytest.mark.parametrize("method", [SOR, SHIFT, DEFAULT], ids=["sor", "shift-paper", "default"])
def test_one_input_equals_denoise(tmp_path, scene, method):
    want, got = tmp_path / "want.las", tmp_path / "got.las"
    ps("denoise", scene, "-o", want, *method, "-q")
    r = dask("--shard-points", 1500, "denoise", scene, "-o", got, *method)
    assert r.returncode == 0, r.stderr
    assert "shards" in r.stderr and "pass 1" in r.stderr
    assert got.read_bytes() == want.read_bytes()
    # The shared folder (beside the output) is removed after a run.
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pointsieve-dask-")]


@pytest.mark.parametrize("method", [SOR, SHIFT, DEFAULT], ids=["sor", "shift-paper", "default"])
def test_following_shards_equal_denoise(tmp_path, scene, method):
    """Without --shard-points the plan has one shard per worker (3), each shard one task
    through every pass (`shard --follow`): no replays, the same bytes."""
    want, got = tmp_path / "want.las", tmp_path / "got.las"
    ps("denoise", scene, "-o", want, *method, "-q")
    r = dask("denoise", scene, "-o", got, *method)
    assert r.returncode == 0, r.stderr
    assert "in 3 shards" in r.stderr and "passes on 3 shards" in r.stderr, r.stderr
    assert '"replays": 0' in r.stderr and '"merges": 0' in r.stderr, r.stderr
    assert got.read_bytes() == want.read_bytes()


@pytest.mark.parametrize("method", [SOR, SHIFT], ids=["sor", "shift-paper"])
def test_four_tiles_equal_denoise(tmp_path, tiles, method):
    want, got = tmp_path / "want", tmp_path / "got"
    want.mkdir()
    got.mkdir()
    ps("denoise", *tiles, "-o", want, *method, "--mode", "classify", "-q")
    r = dask("--shard-points", 1500, "denoise", *tiles, "-o", got, *method, "--mode", "classify")
    assert r.returncode == 0, r.stderr
    for t in tiles:
        assert (got / t.name).read_bytes() == (want / t.name).read_bytes(), t.name


# What a sharded run's report does not gather from its steps (docs/sharded.md).
COSTS = ["threads", "chunk_target", "chunks", "grid_cells", "resolved", "stage_seconds",
         "seconds", "peak_rss_bytes", "scratch_peak_bytes", "heap_arrays_bytes"]
PASS_COSTS = ["chunks", "loaded", "halo", "knn_queries", "regions", "region_loaded", "seconds"]


def _report_without_costs(path):
    import json

    r = json.loads(path.read_text())
    for k in COSTS:
        del r[k]
    for p in r["passes"]:
        for k in PASS_COSTS:
            del p[k]
    r["outputs"] = [[Path(o).name, n] for o, n in r["outputs"]]
    return r


@pytest.mark.parametrize("size", [["--shard-points", 1500], []], ids=["rounds", "following"])
@pytest.mark.parametrize("method", [SOR, DEFAULT], ids=["sor", "default"])
def test_report_and_plot_equal_denoise(tmp_path, tiles, method, size):
    """--report, --plot and --map on four tiles: the report of denoise but for its costs,
    the plot's and the map's bytes (the driver writes the outputs in one `write` task)."""
    runs = {}
    for who in ["want", "got"]:
        d = tmp_path / who
        d.mkdir()
        args = [*tiles, "-o", d, "--report", d / "r.json", "--plot", d / "p.svg",
                "--map", d / "m.png", *method]
        if who == "want":
            ps("denoise", *args, "-q")
        else:
            r = dask(*size, "denoise", *args)
            assert r.returncode == 0, r.stderr
        runs[who] = (_report_without_costs(d / "r.json"), (d / "p.svg").read_bytes(),
                     (d / "m.png").read_bytes())
    assert len(runs["want"][0]["passes"]) >= 2
    assert runs["got"][0] == runs["want"][0]
    assert runs["got"][1] == runs["want"][1]
    assert runs["got"][2] == runs["want"][2]
    for t in tiles:
        assert (tmp_path / "got" / t.name).read_bytes() == (tmp_path / "want" / t.name).read_bytes()


def test_smooth_is_refused_clearly(tmp_path, scene):
    r = dask("denoise", scene, "-o", tmp_path / "o.las", "--mode", "smooth")
    assert r.returncode == 2
    assert "--mode smooth is not supported" in r.stderr
    assert not (tmp_path / "o.las").exists()


def _vpc(tiles, path):
    """A .vpc over the tiles (the fields pointsieve reads: hrefs and counts)."""
    import json

    import laspy

    feats = [{"type": "Feature", "stac_version": "1.0.0", "id": t.stem,
              "properties": {"pc:count": laspy.read(t).header.point_count},
              "assets": {"data": {"href": f"./{t.name}", "roles": ["data"]}}}
             for t in tiles]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return path


@pytest.mark.parametrize("size", [["--shard-points", 1500], []], ids=["rounds", "following"])
def test_radius_truth_and_vpc_equal_denoise(tmp_path, tiles, size):
    """Refused once: radius, --truth-class and a .vpc with -o DIR through the driver give
    denoise's tiles, .vpc over the outputs and report (truth scores) but for its costs."""
    vpc = _vpc(tiles, tiles[0].parent / "all.vpc")
    runs = {}
    for who in ["want", "got"]:
        d = tmp_path / who
        d.mkdir()
        args = [vpc, "-o", d, "--method", "radius", "--passes", "2", "--truth-class", "7",
                "--report", tmp_path / f"{who}.json"]
        if who == "want":
            ps("denoise", *args, "-q")
        else:
            r = dask(*size, "denoise", *args)
            assert r.returncode == 0, r.stderr
        runs[who] = _report_without_costs(tmp_path / f"{who}.json")
    assert runs["got"] == runs["want"]
    assert runs["want"]["truth"]["labelled"] > 0
    for name in ["all.vpc", *[t.name for t in tiles]]:
        assert (tmp_path / "got" / name).read_bytes() == (tmp_path / "want" / name).read_bytes(), name


@pytest.mark.parametrize("size", [["--shard-points", 1500], []], ids=["rounds", "following"])
def test_worker_killed_mid_pass_gives_the_same_bytes(tmp_path, scene, size):
    want, got = tmp_path / "want.las", tmp_path / "got.las"
    ps("denoise", scene, "-o", want, "--method", "sor", "--passes", "2", "-q")
    flag = tmp_path / "kill-one-worker"
    flag.write_text("the first shard step to claim this kills its worker\n")
    r = dask(*size, "denoise", scene, "-o", got, "--method", "sor", "--passes", "2",
             env=_env(POINTSIEVE_DASK_KILL_FLAG=str(flag)))
    assert r.returncode == 0, r.stderr
    assert not flag.exists() and Path(str(flag) + ".claimed").exists(), "no worker was killed"
    assert got.read_bytes() == want.read_bytes()


def _package_only_env():
    """The environment of a machine with only the package installed: no POINTSIEVE_BIN,
    and no `pointsieve` binary on PATH (the folders that hold one are left out; this
    Python's folder, which has the `pointsieve-dask` script, is put first)."""
    env = {k: v for k, v in os.environ.items() if k != "POINTSIEVE_BIN"}
    keep = [d for d in env.get("PATH", "").split(os.pathsep)
            if d and shutil.which("pointsieve", path=d) is None]
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), *keep])
    assert shutil.which("pointsieve", path=env["PATH"]) is None, env["PATH"]
    return env


@pytest.mark.parametrize("size", [[], ["--shard-points", 5000]], ids=["following", "rounds"])
def test_workers_need_only_the_package(tmp_path, scene, size):
    """Without a binary anywhere (no POINTSIEVE_BIN, none on PATH) the driver and its
    workers run every step through the package's own command line (`python -m
    pointsieve.cli`), the exit-3 rounds included: the bytes of `denoise`."""
    want, got = tmp_path / "want.las", tmp_path / "got.las"
    ps("denoise", scene, "-o", want, *SOR, "--mode", "score", "-q")
    r = dask(*size, "denoise", scene, "-o", got, *SOR, "--mode", "score",
             env=_package_only_env())
    assert r.returncode == 0, r.stderr
    assert ('"replays": 0' in r.stderr) == (size == []), r.stderr
    assert got.read_bytes() == want.read_bytes()


def test_foreign_file_in_shared_folder_is_named(tmp_path, scene):
    shared = tmp_path / "shared"
    (shared / "pass-1").mkdir(parents=True)
    (shared / "pass-1" / "old-notes.bin").write_bytes(b"x")
    r = dask("--shared", shared, "--shard-points", 1500, "denoise", scene, "-o", tmp_path / "o.las",
             "--method", "sor")
    assert r.returncode == 2, r.stderr
    assert "old-notes.bin" in r.stderr and "stale or foreign" in r.stderr
    assert not (tmp_path / "o.las").exists()


def test_stale_run_in_shared_folder_is_refused(tmp_path, scene):
    shared = tmp_path / "shared"
    r = dask("--shared", shared, "--keep-shared", "--shard-points", 1500, "denoise", scene,
             "-o", tmp_path / "a.las", "--method", "sor")
    assert r.returncode == 0, r.stderr
    # Another configuration over the same folder: the old run's files are not mixed in.
    r = dask("--shared", shared, "--shard-points", 1500, "denoise", scene, "-o", tmp_path / "b.las",
             "--method", "sor", "--k", "6")
    assert r.returncode == 2
    assert "plan.json" in r.stderr and "another run" in r.stderr
    assert not (tmp_path / "b.las").exists()


def test_rerun_over_the_same_folder_gives_the_same_bytes(tmp_path, scene):
    shared, out = tmp_path / "shared", tmp_path / "o.las"
    args = ["--shared", shared, "--keep-shared", "--shard-points", 1500, "denoise", scene, "-o", out,
            "--method", "sor", "--mode", "score"]
    r = dask(*args)
    assert r.returncode == 0, r.stderr
    first = out.read_bytes()
    out.unlink()
    r = dask("--resume", *args)  # every step runs a second time over its own files
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == first


def test_input_missing_on_the_workers_is_named(tmp_path, scene):
    local = tmp_path / "in.las"
    local.write_bytes(scene.read_bytes())
    shared, out = tmp_path / "shared", tmp_path / "o.las"
    shared.mkdir()
    # The plan the driver makes (its arguments in its order), made by hand.
    ps("plan", local, "-o", out, "--method", "sor", "--threads", "1", "--shared", shared,
       "--shard-points", 1500)
    local.unlink()  # as if the workers did not see the file
    r = dask("--shared", shared, "--shard-points", 1500, "--resume", "denoise", local, "-o", out,
             "--method", "sor")
    assert r.returncode == 2, r.stderr
    assert str(local) in r.stderr and "missing" in r.stderr
    assert not out.exists()


def test_resume_of_another_command_is_refused(tmp_path, scene):
    """Regression: `--resume --shared S denoise OTHER -o b.las` over S holding the plan of
    a run for a.las exited 0, replayed the old plan over a.las and never wrote b.las."""
    shared, a, b = tmp_path / "shared", tmp_path / "a.las", tmp_path / "b.las"
    other = tmp_path / "other.las"
    ps("synth", "plane", "-o", other, "--points", 3000, "--seed", 2)
    r = dask("--shared", shared, "--keep-shared", "--shard-points", 1500, "denoise", scene,
             "-o", a, "--method", "sor")
    assert r.returncode == 0, r.stderr
    a.write_bytes(b"the user's own file since")
    for cmd in (["denoise", other, "-o", b, "--method", "sor"],   # another input and output
                ["denoise", scene, "-o", b, "--method", "sor"],   # another output
                ["denoise", scene, "-o", a, "--method", "sor", "--k", "5"]):  # other options
        r = dask("--resume", "--shared", shared, "--shard-points", 1500, *cmd)
        assert r.returncode == 2, r.stderr
        assert "plan.json" in r.stderr and "another command" in r.stderr, r.stderr
        assert not b.exists()
        assert a.read_bytes() == b"the user's own file since"
    # --resume without the folder to resume.
    r = dask("--resume", "denoise", scene, "-o", b, "--method", "sor")
    assert r.returncode == 2 and "--resume needs --shared" in r.stderr, r.stderr


@pytest.mark.parametrize("sched,msg", [("local:0", "can never run a task"),
                                       ("local:-2", "can never run a task"),
                                       ("local:abc", "whole number")])
def test_scheduler_that_can_never_run_is_refused(tmp_path, scene, sched, msg):
    """Regression: local:0 hung after the plan; local:abc gave a raw ValueError."""
    out = tmp_path / "o.las"
    r = subprocess.run([str(DRIVER), "--scheduler", sched, "denoise", scene, "-o", out,
                        "--method", "sor"], capture_output=True, text=True, env=_env(),
                       timeout=60)
    assert r.returncode == 2, r.stderr
    assert msg in r.stderr and "Traceback" not in r.stderr and "ValueError" not in r.stderr
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pointsieve-dask-")]


def test_scheduler_without_workers_times_out(tmp_path, scene):
    """A scheduler that never gets a worker: a message after --worker-timeout, not a hang."""
    from dask.distributed import LocalCluster

    out = tmp_path / "o.las"
    with LocalCluster(n_workers=0, processes=False, protocol="tcp://", host="127.0.0.1",
                      dashboard_address=":0") as cluster:
        r = subprocess.run([str(DRIVER), "--scheduler", cluster.scheduler_address,
                            "--worker-timeout", "2", "denoise", scene, "-o", out,
                            "--method", "sor"], capture_output=True, text=True, env=_env(),
                           timeout=120)
        assert r.returncode == 1, r.stderr
        assert "no worker after 2 s" in r.stderr, r.stderr
        # The wait from the environment, and a bad one refused before any work.
        r = subprocess.run([str(DRIVER), "--scheduler", cluster.scheduler_address,
                            "denoise", scene, "-o", out, "--method", "sor"],
                           capture_output=True, text=True,
                           env=_env(POINTSIEVE_DASK_WORKER_TIMEOUT="1"), timeout=120)
        assert r.returncode == 1 and "no worker after 1 s" in r.stderr, r.stderr
        r = subprocess.run([str(DRIVER), "--scheduler", cluster.scheduler_address,
                            "denoise", scene, "-o", out, "--method", "sor"],
                           capture_output=True, text=True,
                           env=_env(POINTSIEVE_DASK_WORKER_TIMEOUT="soon"), timeout=120)
        assert r.returncode == 2 and "not a number of seconds" in r.stderr, r.stderr
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pointsieve-dask-")]


@pytest.mark.parametrize("sig,code,word", [("SIGTERM", 143, "terminated"),
                                           ("SIGINT", 130, "interrupted")])
def test_sigterm_removes_the_runs_shared_folder(tmp_path, scene, sig, code, word):
    """Regression: SIGTERM left the driver's .pointsieve-dask-XXXX folder; Ctrl-C printed a
    21-line traceback."""
    import signal
    import time

    out = tmp_path / "o.las"
    # SIGINT restored in the child: started from a background job it inherits SIGINT
    # ignored, and Python then installs no handler (the signal would be lost).
    p = subprocess.Popen([str(DRIVER), "--scheduler", "local:1", "--shard-points", "1500",
                          "denoise", scene, "-o", out, "--method", "sor"],
                         stderr=subprocess.PIPE, text=True, env=_env(),
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    # Once its plan is in the shared folder (the work has begun).
    while time.time() - t0 < 60 and p.poll() is None:
        if any((d / "plan.json").exists() for d in tmp_path.glob(".pointsieve-dask-*")):
            break
        time.sleep(0.02)
    assert p.poll() is None, "the run ended before it could be stopped"
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert word in err and "Traceback" not in err, err
    assert not out.exists()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".pointsieve-dask-")]


def test_folders_of_killed_drivers_are_removed(tmp_path, scene):
    """Regression: a driver killed by SIGKILL left its .pointsieve-dask-XXXX folder and no
    later run cleaned it. A driver holds a lock in its folder; a later run beside it
    removes those whose lock is free and keeps a live driver's (its lock held)."""
    import fcntl

    dead, live = tmp_path / ".pointsieve-dask-dead1", tmp_path / ".pointsieve-dask-live1"
    for d in (dead, live):
        d.mkdir()
        (d / "plan.json").write_text("{}")
        (d / ".driver.pointsieve-lock.tmp").write_text("")
    with open(live / ".driver.pointsieve-lock.tmp", "r+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        out = tmp_path / "o.las"
        r = dask("--shard-points", 5000, "denoise", scene, "-o", out, "--method", "sor")
        assert r.returncode == 0, r.stderr
    assert not dead.exists() and f"removed {dead}" in r.stderr, r.stderr
    assert (live / "plan.json").exists()
    assert out.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".pointsieve-dask-")) \
        == [live.name]
