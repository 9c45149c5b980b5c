"""The Python module against the CLI: the same points get the same decisions (every
point's), the same options the same refusals and messages, denoise_files the same bytes.

The CLI binary is POINTSIEVE_BIN, or target/release/pointsieve, or target/debug/pointsieve
of the repository; a missing binary or laspy is a failure, not a skip.
"""

import json
import os
import re
import subprocess
from pathlib import Path

import laspy
import numpy as np
import pytest

import pointsieve as ps
from pointsieve import _native

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"


def cli_bin():
    env = os.environ.get("POINTSIEVE_BIN")
    if env:
        return env
    for p in (REPO / "target" / "release" / "pointsieve", REPO / "target" / "debug" / "pointsieve"):
        if p.exists():
            return str(p)
    raise AssertionError("no pointsieve binary: set POINTSIEVE_BIN or build target/release/pointsieve")


def cli(*args, ok=True):
    r = subprocess.run([cli_bin(), *map(str, args)], capture_output=True, text=True)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


SWITCHES = {"allow-mixed-crs", "allow-precision-loss", "include-withheld", "quiet", "verbose"}


def as_keywords(msg):
    """The CLI's message as Python says it: each --flag as the keyword that sets it."""
    def kw(m):
        name = m.group(1)
        word = name.replace("-", "_") + ("_" if name in ("lambda", "class") else "")
        after = msg[m.end():m.end() + 1]
        return word + ("=True" if name in SWITCHES and after != ":" else "")
    return re.sub(r"(?<![A-Za-z0-9])--([a-z][a-z-]*[a-z]|[a-z])", kw, msg)


def cli_error(*args):
    """The CLI's error text: the `pointsieve: error:` line, or clap's first line."""
    r = cli(*args, ok=False)
    assert r.returncode == 2, (r.returncode, r.stderr)
    first = r.stderr.strip().splitlines()[0]
    for prefix in ("pointsieve: error: ", "error: "):
        if first.startswith(prefix):
            return first[len(prefix):]
    raise AssertionError(r.stderr)


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    p = tmp_path_factory.mktemp("scene") / "scene.las"
    cli("synth", "scene", "--points", 50000, "-o", p)
    return p


def read(path):
    las = laspy.read(path)
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    return las, xyz


def cli_removed(path, tmp_path, *flags):
    """The CLI's removed set: the points its withheld mode flags (that were not before)."""
    out = tmp_path / "cli-out.las"
    cli("denoise", path, "-o", out, "--mode", "withheld", "-q", *flags)
    before = np.asarray(laspy.read(path).withheld, dtype=bool)
    after = np.asarray(laspy.read(out).withheld, dtype=bool)
    assert len(before) == len(after)
    return after & ~before


def py_removed(path, **options):
    las, xyz = read(path)
    return ps.denoise(
        xyz,
        quantum=float(min(las.header.scales)),
        ignore=np.asarray(las.withheld, dtype=bool),
        **options,
    )


CASES = [
    ("sor", ["--method", "sor"], dict(method="sor")),
    ("sor-k20-sigma1", ["--method", "sor", "--k", "20", "--sigma", "1"], dict(method="sor", k=20, sigma=1.0)),
    ("radius", ["--method", "radius", "--radius", "3", "--min-neighbours", "4"],
     dict(method="radius", radius=3.0, min_neighbours=4)),
    ("shift-adaptive", [], {}),
    ("shift-paper", ["--threshold", "paper"], dict(threshold="paper")),
    ("shift-paper-full-2passes", ["--threshold", "paper", "--shift", "full", "--passes", "2"],
     dict(threshold="paper", shift="full", passes=2)),
]


@pytest.mark.parametrize("name,flags,options", CASES, ids=[c[0] for c in CASES])
def test_mask_equals_cli_on_a_scene(scene, tmp_path, name, flags, options):
    want = cli_removed(scene, tmp_path, *flags)
    got = py_removed(scene, **options)
    assert got.dtype == np.bool_ and got.shape == want.shape
    assert want.sum() > 0, "the scene has noise: a run that removes nothing proves little"
    assert np.array_equal(got, want), f"{(got != want).sum()} points differ"


@pytest.mark.parametrize("name,flags,options", [CASES[0], CASES[3], CASES[4]],
                         ids=["sor", "shift-adaptive", "shift-paper"])
def test_mask_equals_cli_on_autzen(tmp_path, name, flags, options):
    path = DATA / "autzen_trim.laz"
    want = cli_removed(path, tmp_path, *flags)
    got = py_removed(path, **options)
    assert want.sum() > 0
    assert np.array_equal(got, want), f"{(got != want).sum()} points differ"


def test_chunks_and_threads_do_not_change_the_mask(scene):
    """The engine's promise holds through the module: any chunk size, any thread count."""
    a = py_removed(scene)
    b = py_removed(scene, chunk_points=3000, threads=1, memory="16MiB")
    assert np.array_equal(a, b)


def test_ignored_points_as_the_cli_ignores_a_class(scene, tmp_path):
    las, xyz = read(scene)
    cls = np.asarray(las.classification)
    want = cli_removed(scene, tmp_path, "--method", "sor", "--ignore-class", "2")
    got = ps.denoise(xyz, method="sor", quantum=float(min(las.header.scales)), ignore=cls == 2)
    assert not got[cls == 2].any()
    assert np.array_equal(got, want)


def test_quantum_is_what_makes_a_las_file_exact(tmp_path):
    """On a lattice on the LAS grid the threshold floor (half the scale) decides: with
    quantum= the LAS scale the mask is the CLI's; with float64's step it is not."""
    g = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0)), -1).reshape(-1, 2)
    xyz = np.column_stack([g, np.zeros(len(g))])
    xyz[::97, 2] = 0.001
    h = laspy.LasHeader(point_format=1, version="1.2")
    h.scales = [0.001] * 3
    h.offsets = [0.0] * 3
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    path = tmp_path / "grid.las"
    las.write(path)
    want = cli_removed(path, tmp_path)
    assert np.array_equal(py_removed(path), want)
    _, xyz = read(path)
    assert not np.array_equal(ps.denoise(xyz), want)


def test_tiles_of_different_scales_take_the_coarsest(tmp_path):
    """Several LAS tiles: the CLI's floor is the largest of their smallest scales; with
    that quantum= the mask over the concatenated points is the CLI's over the tiles."""
    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(40.0)), -1).reshape(-1, 2)
    paths = []
    for i, scale in enumerate((0.001, 0.01)):
        xyz = np.column_stack([g[:, 0] + 30 * i, g[:, 1], np.zeros(len(g))])
        xyz[::89, 2] = 0.01
        h = laspy.LasHeader(point_format=1, version="1.2")
        h.scales = [scale] * 3
        h.offsets = [0.0] * 3
        las = laspy.LasData(h)
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        paths.append(tmp_path / f"tile{i}.las")
        las.write(paths[-1])
    out = tmp_path / "out"
    out.mkdir()
    cli("denoise", *paths, "-o", out, "--mode", "withheld", "-q")
    want = np.concatenate([np.asarray(laspy.read(out / p.name).withheld, dtype=bool) for p in paths])
    xyz = np.concatenate([read(p)[1] for p in paths])
    assert np.array_equal(ps.denoise(xyz, quantum=0.01), want)
    assert not np.array_equal(ps.denoise(xyz, quantum=0.001), want)


def write_ply_f64(path, xyz):
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(xyz)}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(np.ascontiguousarray(xyz, dtype="<f8").tobytes())


def test_default_quantum_is_the_cli_on_a_ply_of_doubles(scene, tmp_path):
    """Without quantum=, the points are taken as float64 coordinates: the CLI's floor on
    a PLY of doubles, so the masks are equal there too."""
    _, xyz = read(scene)
    # Off the LAS grid, so the floor of the LAS scale would not apply.
    xyz = xyz + np.random.default_rng(3).normal(0, 1e-4, xyz.shape)
    ply = tmp_path / "scene.ply"
    write_ply_f64(ply, xyz)
    for flags, options in ([["--method", "sor"], dict(method="sor")], [[], {}]):
        got = ps.denoise(xyz, **options)
        assert got.any()
        # A PLY output has no withheld flag: the removed set is what remove mode drops.
        out_rm = tmp_path / "rm.ply"
        cli("denoise", ply, "-o", out_rm, "-q", *flags)
        kept = read_ply_f64(out_rm)
        assert len(kept) == (~got).sum(), (len(kept), (~got).sum())
        assert np.array_equal(kept, xyz[~got])


def test_las_scale_sets_the_step_of_a_ply_written_as_las(scene, tmp_path):
    """las_scale= is the CLI's --las-scale: the same points at the same step; refused
    (with the CLI's message) when no PLY is written as LAS."""
    _, xyz = read(scene)
    ply = tmp_path / "scene.ply"
    write_ply_f64(ply, xyz)
    out = tmp_path / "py.las"
    ps.denoise_files(ply, out, method="sor", las_scale=0.01)
    want = tmp_path / "cli.las"
    cli("denoise", ply, "-o", want, "-q", "--method", "sor", "--las-scale", "0.01")
    a, b = laspy.read(out), laspy.read(want)
    assert np.allclose(a.header.scales, 0.01)
    assert len(a.points) == len(b.points) > 0
    for axis in "XYZ":
        assert np.array_equal(a[axis], b[axis])
    err = cli_error("denoise", scene, "-o", tmp_path / "o.las", "--las-scale", "0.01")
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise_files(scene, tmp_path / "o.las", las_scale=0.01)
    assert str(e.value) == as_keywords(err)
    assert "keep their own scale" in err


def read_ply_f64(path):
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode()
    assert "property double x" in head, head
    return np.frombuffer(data[end:], dtype="<f8").reshape(-1, 3)


# Each refusal as the CLI gives it: (CLI flags, Python options).
REFUSALS = [
    (["--method", "sor", "--radius", "1"], dict(method="sor", radius=1.0)),
    (["--method", "radius", "--k", "5"], dict(method="radius", k=5)),
    (["--threshold", "paper", "--eps-floor", "0.5"], dict(threshold="paper", eps_floor=0.5)),
    (["--threshold", "paper", "--clusters", "off"], dict(threshold="paper", clusters="off")),
    (["--method", "sor", "--lambda", "0.3"], dict(method="sor", lambda_=0.3)),
    (["--k", "0"], dict(k=0)),
    (["--k", "5000"], dict(k=5000)),
    (["--lambda", "1.5"], dict(lambda_=1.5)),
    (["--mu", "-0.2"], dict(mu=-0.2)),
    (["--sigma", "0"], dict(sigma=0.0)),
    (["--passes", "0"], dict(passes=0)),
    (["--method", "radius", "--radius", "-1"], dict(method="radius", radius=-1.0)),
    (["--eps-floor", "-1"], dict(eps_floor=-1.0)),
    (["--memory", "1MiB"], dict(memory="1MiB")),
    (["--chunk-points", "10"], dict(chunk_points=10)),
    (["--threads", "100000"], dict(threads=100000)),
]


@pytest.mark.parametrize("flags,options", REFUSALS, ids=[" ".join(f) for f, _ in REFUSALS])
def test_refusals_have_the_cli_message(scene, tmp_path, flags, options):
    want = cli_error("denoise", scene, "-o", tmp_path / "o.las", *flags)
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise(np.zeros((10, 3)), **options)
    assert str(e.value) == as_keywords(want)
    assert "--" not in str(e.value)
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise_files(scene, tmp_path / "o.las", **options)
    assert str(e.value) == as_keywords(want)
    assert not (tmp_path / "o.las").exists()


# Values clap cannot parse: the Python message starts with clap's first line.
UNPARSED = [
    (["--method", "foo"], dict(method="foo")),
    (["--threshold", "median"], dict(threshold="median")),
    (["--clusters", "maybe"], dict(clusters="maybe")),
    (["--smoother", "box"], dict(smoother="box")),
    (["--memory", "12parsecs"], dict(memory="12parsecs")),
]


@pytest.mark.parametrize("flags,options", UNPARSED, ids=[" ".join(f) for f, _ in UNPARSED])
def test_unparsable_values_have_clap_wording(scene, tmp_path, flags, options):
    want = cli_error("denoise", scene, "-o", tmp_path / "o.las", *flags)
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise(np.zeros((10, 3)), **options)
    assert str(e.value).startswith(as_keywords(want)), (str(e.value), want)


def test_bad_input_files_say_their_kind_of_fault(scene, tmp_path):
    """A batch caller can tell a cut-off file (fetch it again) from an unsupported one
    (convert it) without parsing the message."""
    whole = Path(scene).read_bytes()
    cut = tmp_path / "cut.las"
    cut.write_bytes(whole[: len(whole) // 2])
    newer = tmp_path / "v15.las"
    newer.write_bytes(whole[:25] + bytes([5]) + whole[26:])  # LAS 1.5: not yet a version
    empty = tmp_path / "empty.las"
    empty.write_bytes(b"")
    for path, fault in [(cut, "truncated"), (newer, "unsupported"), (empty, "not_format"),
                        (tmp_path / "missing.las", "unreadable")]:
        with pytest.raises(ps.PointsieveError) as e:
            ps.denoise_files([str(path)], str(tmp_path / "out.las"))
        assert e.value.fault == fault, (path, str(e.value))
        assert str(path) in str(e.value)
    # Errors about options have no kind of fault.
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise(np.zeros((10, 3)), k=0)
    assert e.value.fault is None


def test_scanner_keyword_is_the_clis_flag(scene, tmp_path):
    """`scanner=` takes what `--scanner` takes (and three numbers), with its refusal."""
    cli_out, py_out = tmp_path / "cli.las", tmp_path / "py.las"
    cli("denoise", scene, "-o", cli_out, "-q", "--scanner", "10,20,1.5")
    ps.denoise_files([str(scene)], str(py_out), scanner=(10, 20, 1.5), quiet=True)
    assert cli_out.read_bytes() == py_out.read_bytes()
    want = cli_error("denoise", scene, "-o", tmp_path / "o.las", "--scanner", "1,2")
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise_files([str(scene)], str(tmp_path / "o.las"), scanner="1,2")
    assert str(e.value).startswith(as_keywords(want)), (str(e.value), want)


def test_missing_scratch_folder_is_refused_and_not_created(tmp_path):
    """Regression: scratch="/typo/path" created the whole folder chain and left it."""
    typo = tmp_path / "typo" / "path"
    with pytest.raises(ps.PointsieveError, match="not an existing folder") as e:
        ps.denoise(np.random.default_rng(1).random((200, 3)), scratch=str(typo))
    assert str(typo) in str(e.value)
    assert not (tmp_path / "typo").exists()


def test_bad_arrays():
    with pytest.raises(ps.PointsieveError, match=r"N x 3 array, got shape \(10, 2\)"):
        ps.denoise(np.zeros((10, 2)))
    with pytest.raises(ps.PointsieveError, match=r"N x 3 array, got shape \(30,\)"):
        ps.denoise(np.zeros(30))
    with pytest.raises(ps.PointsieveError, match="real numbers"):
        ps.denoise(np.array([["a", "b", "c"]]))
    with pytest.raises(ps.PointsieveError, match="ignore: must be a bool array of 10 values"):
        ps.denoise(np.zeros((10, 3)), ignore=np.zeros(9, dtype=bool))
    with pytest.raises(TypeError, match="unexpected keyword argument 'radius_'"):
        ps.denoise(np.zeros((10, 3)), radius_=1.0)
    with pytest.raises(ps.PointsieveError, match="quantum: must be a finite number >= 0"):
        ps.denoise(np.zeros((10, 3)), quantum=-1.0)
    # Not C-contiguous or not float64: converted, same result.
    pts = np.random.default_rng(0).random((500, 3))
    assert np.array_equal(ps.denoise(np.asfortranarray(pts), method="sor"), ps.denoise(pts, method="sor"))
    assert issubclass(ps.PointsieveError, ValueError)


def test_bad_coordinates_have_the_cli_message(tmp_path):
    """Non-finite or huge coordinates: the CLI's messages on a PLY holding them, with the
    row for the vertex or record."""
    for bad, cli_word in ((np.nan, "vertex"), (np.inf, "vertex"), (-1e200, "record")):
        xyz = np.random.default_rng(1).random((100, 3))
        xyz[17, 1] = bad
        ply = tmp_path / "bad.ply"
        write_ply_f64(ply, xyz)
        want = cli_error("denoise", ply, "-o", tmp_path / "o.ply")
        with pytest.raises(ps.PointsieveError) as e:
            ps.denoise(xyz)
        got = str(e.value)
        assert got.startswith("xyz: row 17: "), got
        core = got[len("xyz: row 17: "):]
        # The CLI adds where to look in a file: "(check the scale and offset)".
        assert want.startswith(f"{ply}: {cli_word} 17: {core}"), (want, got)


def test_degenerate_input_warns_as_the_cli():
    with pytest.warns(ps.PointsieveWarning, match="fewer than k"):
        m = ps.denoise(np.zeros((5, 3)) + np.arange(5)[:, None])
    assert not m.any()


def strip_volatile(report):
    """The report without what differs between two identical runs: times, memory, paths."""
    r = json.loads(json.dumps(report))
    for k in ("seconds", "stage_seconds", "peak_rss_bytes", "inputs", "outputs"):
        r.pop(k, None)
    for p in r.get("passes", []):
        p.pop("seconds", None)
    return r


@pytest.mark.parametrize("flags,options", [
    (["--method", "sor", "--mode", "classify"], dict(method="sor", mode="classify")),
    (["--threshold", "paper", "--truth-class", "7"], dict(threshold="paper", truth_class=[7])),
    (["--method", "radius", "--radius", "3", "--mode", "score"], dict(method="radius", radius=3.0, mode="score")),
], ids=["sor-classify", "paper-truth", "radius-score"])
def test_denoise_files_writes_the_cli_bytes(scene, tmp_path, flags, options):
    cli_out, py_out = tmp_path / "cli.laz", tmp_path / "py.laz"
    cli_rep, py_rep = tmp_path / "cli.json", tmp_path / "py.json"
    cli("denoise", scene, "-o", cli_out, "-q", "--report", cli_rep, *flags)
    report = ps.denoise_files([scene], py_out, report=py_rep, **options)
    assert py_out.read_bytes() == cli_out.read_bytes()
    cli_report = json.loads(cli_rep.read_text())
    assert report == json.loads(py_rep.read_text())
    assert strip_volatile(report) == strip_volatile(cli_report)
    assert report["removed"] > 0
    assert report["outputs"][0][0] == str(py_out)


def test_denoise_files_refuses_before_any_work(scene, tmp_path):
    for flags, options, out in [
        ([], {}, tmp_path / "o.txt"),
        ([], {}, tmp_path / "missing" / "o.las"),
        (["--mode", "smooth", "--method", "sor"], dict(mode="smooth", method="sor"), tmp_path / "o.las"),
    ]:
        want = cli_error("denoise", scene, "-o", out, *flags)
        with pytest.raises(ps.PointsieveError) as e:
            ps.denoise_files(scene, out, **options)
        assert str(e.value) == as_keywords(want)
    missing = tmp_path / "nope.las"
    want = cli_error("denoise", missing, "-o", tmp_path / "o.las")
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise_files(missing, tmp_path / "o.las")
    assert str(e.value) == as_keywords(want)
    assert not (tmp_path / "o.las").exists()


def test_ctrl_c_stops_the_run_and_raises_keyboard_interrupt(tmp_path):
    """SIGINT during a run: the engine stops at its next chunk, its scratch folder is
    removed, and the caller gets KeyboardInterrupt (the GIL is released meanwhile).

    The child installs Python's SIGINT handler itself: started from a background job
    (`./.ci/run &`), it inherits SIGINT ignored, and Python then installs none, so the
    signal was lost and the run finished (regression of 2026-12-17). The signal is sent
    once the run's scratch folder exists (the run has started) rather than after a fixed
    sleep, on a cloud that takes several seconds."""
    import signal
    import sys
    import time

    script = f"""
import signal, sys, time, numpy as np, pointsieve as ps
signal.signal(signal.SIGINT, signal.default_int_handler)
xyz = np.random.default_rng(0).random((1_000_000, 3)) * [100, 100, 1]
print("start", flush=True)
t = time.monotonic()
try:
    ps.denoise(xyz, chunk_points=5000, scratch={str(tmp_path)!r})
    print("finished", flush=True)
except KeyboardInterrupt:
    print("interrupted %.2f" % (time.monotonic() - t), flush=True)
"""
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "start"
    deadline = time.monotonic() + 60
    while not any(tmp_path.iterdir()):
        assert time.monotonic() < deadline, "the run made no scratch folder in 60 s"
        assert p.poll() is None, "the run ended before its scratch folder was seen"
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    assert out.startswith("interrupted"), out
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())


def test_errors_name_the_keyword_not_the_flag(tmp_path):
    """Regression: Python errors said "or --allow-mixed-crs to merge anyway"."""
    data = DATA
    (tmp_path / "out").mkdir()
    with pytest.raises(ps.PointsieveError) as e:
        ps.denoise_files([data / "autzen_trim.laz", data / "norway_class7.laz"], tmp_path / "out")
    assert "allow_mixed_crs=True" in str(e.value) and "--" not in str(e.value), str(e.value)


def test_denoise_files_takes_map_format_verbose_and_bytes(scene, tmp_path, capfd):
    """Regression: denoise_files had no map=, format= or verbose= and refused bytes paths,
    although its options are the CLI's."""
    want = tmp_path / "cli"
    got = tmp_path / "py"
    want.mkdir()
    got.mkdir()
    cli("denoise", scene, "-o", want, "--format", "laz", "--method", "sor", "-q",
        "--map", want / "m.png")
    capfd.readouterr()
    report = ps.denoise_files([os.fsencode(scene)], os.fsencode(got), format="laz", method="sor",
                              map=os.fsencode(got / "m.png"), verbose=True)
    err = capfd.readouterr().err
    name = Path(scene).stem + ".laz"
    assert (got / name).read_bytes() == (want / name).read_bytes()
    assert (got / "m.png").read_bytes() == (want / "m.png").read_bytes()
    assert report["outputs"][0][0].endswith(name)
    assert "pointsieve: [" in err and "s] " in err, err


def help_flags():
    """The flags `pointsieve denoise --help` lists, but -o and --help."""
    names = set()
    for line in cli("denoise", "--help").stdout.splitlines():
        m = re.match(r"  +(?:-\w, )?--([a-z-]+)", line)
        if m:
            names.add(m.group(1))
    return names - {"output", "help"}


def test_keywords_are_the_option_table_and_the_clis_flags(tmp_path):
    """The keywords come from the option table (src/options.rs): denoise_files takes
    exactly the CLI's flags, denoise the detector's and the resources' plus quantum and
    scratch; each one listed is taken (a missing input is refused, not the keyword)."""
    kws = _native.KEYWORDS
    keyword = lambda f: f.replace("-", "_") + ("_" if f in ("lambda", "class") else "")
    assert sorted(kws["denoise_files"]) == sorted(keyword(f) for f in help_flags())
    assert set(kws["denoise"]) - {"quantum", "scratch"} <= set(kws["denoise_files"])
    assert {"quantum", "scratch", "k", "memory"} <= set(kws["denoise"])
    missing, out = str(tmp_path / "none.las"), str(tmp_path / "o.las")
    for kw in kws["denoise_files"]:
        with pytest.raises(ps.PointsieveError, match="none.las"):
            _native.denoise_files([missing], out, **{kw: None})
    xyz = np.random.default_rng(0).random((200, 3))
    for kw in kws["denoise"]:
        mask, _ = _native.denoise(xyz, None, **{kw: None})
        assert mask.shape == (200,)
    with pytest.raises(TypeError, match="unexpected keyword argument 'scratch'"):
        _native.denoise_files([missing], out, scratch=None)
    with pytest.raises(TypeError, match="unexpected keyword argument 'mode'"):
        _native.denoise(xyz, None, mode=None)


def module_cli(*args):
    """`python -m pointsieve.cli ARGS`: the binary's code as the module carries it."""
    import sys

    return subprocess.run([sys.executable, "-m", "pointsieve.cli", *map(str, args)],
                          capture_output=True, text=True)


def test_module_command_line_is_the_binary(scene, tmp_path):
    """`python -m pointsieve.cli` (what a Dask worker with only the package runs) writes
    the binary's bytes, prints its output, exits with its codes and its messages."""
    a, b = tmp_path / "a.las", tmp_path / "b.las"
    flags = ["--method", "sor", "--mode", "classify", "-q"]
    cli("denoise", scene, "-o", a, *flags)
    r = module_cli("denoise", scene, "-o", b, *flags)
    assert r.returncode == 0, r.stderr
    assert b.read_bytes() == a.read_bytes()
    for args in (["--version"], ["info", scene]):
        r, want = module_cli(*args), cli(*args)
        assert (r.returncode, r.stdout) == (0, want.stdout), r.stderr
    # Bad input and bad usage: exit 2, the binary's message, nothing written.
    missing, out = tmp_path / "missing.las", tmp_path / "c.las"
    for args in (["denoise", missing, "-o", out], ["denoise", scene, "-o", out, "--k", "zero"]):
        r, want = module_cli(*args), cli(*args, ok=False)
        assert (r.returncode, r.stderr) == (2, want.stderr), r.stderr
        assert not out.exists()
    assert str(missing) in module_cli("denoise", missing, "-o", out).stderr
