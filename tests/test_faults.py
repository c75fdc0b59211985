"""Fault injection: writes killed at every file operation, concurrent writers, a dask
worker killed mid-sweep, damaged files and folders of another format version.

Every kill is deterministic: a child process installs a hook that sends the signal to
itself just before the k-th file operation (``os.replace``, ``os.rename`` or
``os.unlink``) of a :class:`kdrc.io.folders.Staging` write, for every k of the write.
After each kill the folder is either absent, or complete (``load_result`` verifies every
hash) and equal to one of the results written there, or refused as incomplete; and a
rerun with ``force`` succeeds and leaves no temporary folder behind.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from kdrc import load_config, load_result, results_equal, save_result, solve_config
from kdrc.cli.app import app
from kdrc.control.store import FORMAT_VERSION, read_manifest
from kdrc.core.errors import ResultError
from kdrc.io.folders import MANIFEST, Staging
from kdrc.io.tables import write_transitions_csv
from kdrc.reference.systems import sample_transitions

SIGNALS = {"SIGKILL": signal.SIGKILL, "SIGTERM": signal.SIGTERM, "SIGINT": signal.SIGINT}
TIMEOUT = 240  # seconds: a bound on every child process, never an expectation

PROBLEM = """\
[data]
path = "tcl.csv"
state = ["temp"]
action = ["on"]
next_state = ["temp_next"]

[kernel]
state = {{ type = "gaussian", gamma = 100.0 }}
action = {{ type = "delta" }}

[embedding]
regularization = 0.01

[problem]
type = "safety"
horizon = 2
safe_set = {{ lower = [19.0], upper = [22.0] }}
actions = [[0.0], [1.0]]

[ambiguity]
type = "mmd-ball"
radii = {radii}

[output]
grid = {{ lower = [18.5], upper = [22.5], points = [9] }}
"""

# Installed in a child process: arm(k, sig) sends ``sig`` to the process just before the
# k-th file operation of a Staging write (counted from the moment its temporary folder
# exists); ``pause`` instead of a signal holds the write there.  k = 0 never fires.
HOOK = r"""
import os, signal, time
import kdrc.io.folders as _folders

def arm(k, sig=None, pause=None):
    state = {"armed": False, "n": 0}
    enter = _folders.Staging.__enter__
    def armed_enter(self):
        path = enter(self)
        state["armed"] = True
        return path
    _folders.Staging.__enter__ = armed_enter
    def wrap(real):
        def op(*args, **kwargs):
            if state["armed"]:
                state["n"] += 1
                if state["n"] == k:
                    if pause is not None:
                        pause()
                    else:
                        os.kill(os.getpid(), sig)
            return real(*args, **kwargs)
        return op
    for name in ("replace", "rename", "unlink"):
        setattr(os, name, wrap(getattr(os, name)))
    return state

def wait_for(ready, go, limit=200.0):
    open(ready, "w").close()
    t = time.monotonic()
    while not os.path.exists(go):
        if time.monotonic() - t > limit:
            os._exit(4)
        time.sleep(0.01)
"""

# Solves both problems once, saves the references, then forks one child per case that
# writes the new result with the hook armed; reports how each child ended.
FORK_DRIVER = (
    HOOK
    + r"""
import json, sys, traceback
from kdrc import load_config, save_result, solve_config
spec = json.load(open(sys.argv[1]))
new = solve_config(load_config(spec["problem"]))
old = solve_config(load_config(spec["old_problem"]))
save_result(new, spec["ref_new"], plots=False)
save_result(old, spec["ref_old"], plots=False)

def run_case(out, k, sig, prefill):
    if prefill:
        save_result(old, out, plots=False)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 3
        try:
            os.close(r)
            signal.alarm(120)  # a bound: a stuck child dies
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            state = arm(k, sig)
            try:
                save_result(new, out, force=prefill, plots=False)
                code = 0
            except KeyboardInterrupt:
                code = 130
            os.write(w, str(state["n"]).encode())
        except BaseException:
            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(w)
    _, status = os.waitpid(pid, 0)
    ops = os.read(r, 64).decode()
    os.close(r)
    killed = os.WTERMSIG(status) if os.WIFSIGNALED(status) else None
    code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else None
    return {"killed": killed, "code": code, "ops": int(ops) if ops else None}

report = {"cases": []}
root = spec["root"]
for prefill in (False, True):
    dry = run_case(os.path.join(root, f"dry-{prefill:d}", "out"), 0, None, prefill)
    assert dry["code"] == 0, dry
    n = dry["ops"]
    report[f"ops_{'replace' if prefill else 'fresh'}"] = n
    for name in spec["signals"]:
        for k in range(1, n + 1):
            out = os.path.join(root, f"{name}-{'replace' if prefill else 'fresh'}-{k}", "out")
            res = run_case(out, k, getattr(signal, name), prefill)
            report["cases"].append(dict(res, out=out, k=k, signal=name, prefill=prefill, n=n))
json.dump(report, open(spec["report"], "w"))
"""
)

# ``kdrc solve`` with the hook armed: argv[1] = k, argv[2] = signal name or "pause",
# argv[3], argv[4] = the ready and go files of a pause; the rest is kdrc's command line.
CLI_DRIVER = (
    HOOK
    + r"""
import sys
k, how, ready, go = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
signal.alarm(200)  # a bound: a stuck child dies
if how == "pause":
    arm(k, pause=lambda: wait_for(ready, go))
else:
    arm(k, getattr(signal, how))
sys.argv = ["kdrc", *sys.argv[5:]]
from kdrc.cli import main
main()
"""
)


def _env() -> dict[str, str]:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")])
    return env


def _leftovers(out: Path) -> list[str]:
    """Temporary folders and lock files of ``out`` next to it and inside it."""
    names = []
    for where in (out.parent, out):
        if where.is_dir():
            names += [
                p.name
                for p in where.iterdir()
                if p.name.startswith(f".{out.name}.kdrc-tmp-") or p.name == f".{out.name}.kdrc-lock"
            ]
    return sorted(names)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Data (100 TCL transitions) and two problems: horizon 2, radii (0, 0.05) and (0, 0.2)."""
    from kdrc import TCL

    d = tmp_path_factory.mktemp("faults")
    tr = sample_transitions(
        TCL(), 100, lower=[19.0], upper=[22.0], seed=5, state_names=("temp",), action_names=("on",)
    )
    write_transitions_csv(tr, d / "tcl.csv", next_state_names=("temp_next",))
    (d / "problem.toml").write_text(PROBLEM.format(radii="[0.0, 0.05]"))
    (d / "old.toml").write_text(PROBLEM.format(radii="[0.0, 0.2]"))
    return d


@pytest.fixture(scope="module")
def solved(work):
    """The new and the old result, solved in this process."""
    new = solve_config(load_config(work / "problem.toml"))
    old = solve_config(load_config(work / "old.toml"))
    assert not np.array_equal(new.values, old.values)  # a mix would show
    return new, old


@pytest.fixture
def saved(solved, tmp_path):
    return save_result(solved[0], tmp_path / "res", plots=False)


# ------------------------------------------------------------ killed writes


@pytest.fixture(scope="module")
def killed(work):
    """Every kill point × SIGKILL/SIGTERM/SIGINT × a fresh folder / a --force replacement."""
    root = work / "killed"
    root.mkdir()
    spec = {
        "problem": str(work / "problem.toml"),
        "old_problem": str(work / "old.toml"),
        "ref_new": str(root / "ref-new"),
        "ref_old": str(root / "ref-old"),
        "root": str(root),
        "signals": list(SIGNALS),
        "report": str(root / "report.json"),
    }
    (root / "spec.json").write_text(json.dumps(spec))
    proc = subprocess.run(
        [sys.executable, "-c", FORK_DRIVER, str(root / "spec.json")],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        cwd=work,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads((root / "report.json").read_text())
    return report, load_result(spec["ref_new"]), load_result(spec["ref_old"])


def test_every_kill_point_was_hit(killed):
    report, _, _ = killed
    # a fresh write: 5 files written atomically (transitions.csv, values.csv, problem.toml,
    # metadata.json, manifest.json; result.npz is written in place), the rename, the lock
    # file's removal; a replacement: the old manifest's removal and 6 moves for the rename
    assert (report["ops_fresh"], report["ops_replace"]) == (7, 13)
    cases = report["cases"]
    assert len(cases) == len(SIGNALS) * (report["ops_fresh"] + report["ops_replace"])
    for c in cases:
        if c["signal"] == "SIGINT":  # KeyboardInterrupt: the write is abandoned, cleaned up
            assert c["code"] == 130, c
        else:
            assert c["killed"] == SIGNALS[c["signal"]], c


def test_a_killed_write_leaves_nothing_or_a_complete_result(killed, solved):
    report, new, old = killed
    outcomes = {"absent": 0, "new": 0, "old": 0, "refused": 0}
    leftovers = dict.fromkeys(SIGNALS, 0)
    for c in report["cases"]:
        out = Path(c["out"])
        if not out.exists():
            assert not c["prefill"], c  # a replaced folder is kept (its files move in)
            outcomes["absent"] += 1
        elif (out / MANIFEST).exists():
            res = load_result(out)  # every listed file is there with its hash
            which = "new" if results_equal(res, new) else "old"
            assert which == "new" or results_equal(res, old), c
            assert which == "new" or c["prefill"], c
            outcomes[which] += 1
        else:  # mid-replacement: the old manifest was removed first, so nothing loads
            assert c["prefill"], c
            with pytest.raises(ResultError, match="not a complete kdrc result"):
                load_result(out)
            outcomes["refused"] += 1
        left = _leftovers(out)
        if c["signal"] == "SIGINT":
            assert left == [], c  # the interrupted write removed its temporary folder
        # SIGKILL and SIGTERM may leave a temporary folder (even a complete one, killed
        # just before its rename) and an unlocked lock file: hidden names that nothing
        # reads as the result, removed by the next write of this folder
        leftovers[c["signal"]] += bool(left)
        save_result(solved[0], out, force=True, plots=False)  # the rerun
        assert results_equal(load_result(out), new), c
        assert _leftovers(out) == [], c
    assert outcomes["absent"] and outcomes["refused"] and outcomes["new"] and outcomes["old"]
    assert leftovers["SIGINT"] == 0 and leftovers["SIGKILL"] > 0
    print(
        f"\n{len(report['cases'])} kills ({report['ops_fresh']} points of a fresh write, "
        f"{report['ops_replace']} of a replacement): {outcomes}; leftovers: {leftovers}"
    )


@pytest.mark.parametrize("name", list(SIGNALS))
def test_kdrc_solve_killed_mid_replacement_then_rerun(work, killed, name, tmp_path):
    """``kdrc solve --force`` over an old result, killed with the manifest gone and half the
    files moved; then ``kdrc solve --force`` again."""
    _, new, _ = killed
    out = tmp_path / "out"
    save_result(load_result(work / "killed" / "ref-old"), out, plots=False)
    k = 9  # 6 atomic writes (4 files, 2 figures), the old manifest's removal, 2 moves
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            CLI_DRIVER,
            str(k),
            name,
            "-",
            "-",
            "solve",
            str(work / "problem.toml"),
            "--out",
            str(out),
            "--force",
            "-q",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        cwd=work,
    )
    if name == "SIGINT":
        assert proc.returncode == 130 and proc.stderr.strip() == "kdrc: interrupted", proc.stderr
        assert _leftovers(out) == []
    else:
        assert proc.returncode == -SIGNALS[name], proc.stderr
    assert not (out / MANIFEST).exists()
    with pytest.raises(ResultError, match="not a complete kdrc result"):
        load_result(out)
    res = CliRunner().invoke(
        app, ["solve", str(work / "problem.toml"), "--out", str(out), "--force", "-q"]
    )
    assert res.exit_code == 0, res.output
    assert results_equal(load_result(out), new)
    assert _leftovers(out) == []


# ------------------------------------------------------------ concurrent writers


def test_a_second_writer_of_the_same_folder_fails_and_nothing_mixes(work, killed, tmp_path):
    """Writer A is held between two file operations of its write (its temporary folder
    exists, the destination does not yet); writer B, with and without --force, fails at
    once with one line; A then completes, with only its own files."""
    _, new, _ = killed
    out = tmp_path / "out"
    ready, go = tmp_path / "ready", tmp_path / "go"
    a = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CLI_DRIVER,
            "2",
            "pause",
            str(ready),
            str(go),
            "solve",
            str(work / "problem.toml"),
            "--out",
            str(out),
            "-q",
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=work,
    )
    try:
        while not ready.exists():  # A reaches the pause, or ends (then it failed)
            with contextlib.suppress(subprocess.TimeoutExpired):
                a.wait(timeout=0.05)
            assert a.returncode is None, a.communicate()
        for extra in ([], ["--force"]):
            res = CliRunner().invoke(
                app, ["solve", str(work / "old.toml"), "--out", str(out), "-q", *extra]
            )
            assert res.exit_code == 1, res.output
            err = res.stderr.strip()
            assert len(err.splitlines()) == 1 and "another kdrc is writing" in err, err
            assert not out.exists()
        go.touch()
        _, err = a.communicate(timeout=TIMEOUT)
    finally:
        if a.poll() is None:
            a.kill()
            a.wait(timeout=30)
    assert a.returncode == 0, err
    manifest = read_manifest(out)  # every hash matches
    assert sorted(p.name for p in out.iterdir()) == sorted([*manifest["files"], MANIFEST])
    assert results_equal(load_result(out), new)
    assert _leftovers(out) == []


def test_staging_admits_one_writer_per_folder(tmp_path):
    out = tmp_path / "out"
    with Staging(out) as tmp:
        (tmp / "a.txt").write_text("first")
        with pytest.raises(ResultError, match="another kdrc is writing"), Staging(out):
            pass
        assert (tmp_path / ".out.kdrc-lock").exists()
    assert (out / "a.txt").read_text() == "first"
    assert _leftovers(out) == []
    with Staging(out, force=True) as tmp:  # free again once the first has committed
        (tmp / "a.txt").write_text("second")
    assert (out / "a.txt").read_text() == "second"


def test_only_this_folders_stale_temporary_folders_are_removed(tmp_path):
    out = tmp_path / "out"
    stale = [tmp_path / ".out.kdrc-tmp-abc_1234", tmp_path / ".out.kdrc-tmp-zzzzzzzz"]
    kept = [
        tmp_path / ".out.kdrc-tmp-short",  # not mkdtemp's name
        tmp_path / ".out2.kdrc-tmp-abcd1234",  # another destination's
        tmp_path / ".out.kdrc-tmp-abcd12345",  # too long
        tmp_path / "out.kdrc-tmp-abcd1234",  # no leading dot
    ]
    for p in stale + kept:
        p.mkdir()
        (p / "x").write_text("x")
    (tmp_path / ".out.kdrc-tmp-filefile").write_text("a file, not a folder")
    with Staging(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert not any(p.exists() for p in stale)
    assert all((p / "x").exists() for p in kept)
    assert (tmp_path / ".out.kdrc-tmp-filefile").is_file()
    inner = out / ".out.kdrc-tmp-q1w2e3r4"  # left inside by a killed --force write
    inner.mkdir()
    with Staging(out, force=True) as tmp:
        (tmp / "a.txt").write_text("b")
    assert not inner.exists() and (out / "a.txt").read_text() == "b"


# ------------------------------------------------------------ a dask worker killed

# Run on every worker: the first sweep task kills its own worker process (SIGKILL) the
# first time it starts (``once``), or every time on a patched worker (not ``once``).
WORKER_FAULT = """
import os, signal
import kdrc.distributed.sweeps as _s
_real = _s._sweep_task
def _faulty(data, spec, cfg, _real=_real):
    if cfg.task == 0 and not ({once} and os.path.exists({mark!r})):
        open({mark!r}, "a").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return _real(data, spec, cfg)
_s._sweep_task = _faulty
"""

TIMING = {"fit_seconds", "solve_seconds"}


def _sweep_rows(path: Path) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("distributed")
    from kdrc import distributed as kd

    with kd.connect(n_workers=2) as client:
        yield client


@pytest.fixture
def faulty_connect(monkeypatch, cluster):
    """``kdrc.distributed.connect`` that installs WORKER_FAULT on the workers first."""
    import kdrc.distributed as kd

    real = kd.connect
    code: dict[str, str] = {}

    @contextlib.contextmanager
    def connect(*args, **kwargs):
        with real(*args, **kwargs) as client:
            client.wait_for_workers(2, timeout=120)
            client.run(exec, code["text"], {})
            yield client

    monkeypatch.setattr(kd, "connect", connect)
    return code


def _plan(work):
    from kdrc.experiments.sweep import plan_sweep

    return plan_sweep(load_config(work / "problem.toml"), regularizations=[0.01, 0.1])


def test_a_worker_killed_mid_sweep_is_retried_with_the_same_numbers(
    work, cluster, faulty_connect, tmp_path
):
    serial = _plan(work).run(tmp_path / "serial", scheduler="serial")
    mark = tmp_path / "killed-once"
    faulty_connect["text"] = WORKER_FAULT.format(once=True, mark=str(mark))
    run = _plan(work).run(tmp_path / "dask", scheduler=cluster.scheduler.address)
    assert mark.exists()  # the worker was killed, dask ran the task again elsewhere
    assert _sweep_rows(run.path / "sweep.csv") == _sweep_rows(serial.path / "sweep.csv")
    with np.load(run.path / "sweep.npz") as a, np.load(serial.path / "sweep.npz") as b:
        assert np.array_equal(a["values"], b["values"])


def test_a_sweep_whose_task_kills_every_worker_writes_nothing(
    work, cluster, faulty_connect, tmp_path
):
    from kdrc.core.errors import NumericalError

    mark = tmp_path / "killed"
    faulty_connect["text"] = WORKER_FAULT.format(once=False, mark=str(mark))

    def no_retries(dask_scheduler):
        old = dask_scheduler.allowed_failures
        dask_scheduler.allowed_failures = 0
        return old

    old = cluster.run_on_scheduler(no_retries)
    try:
        # dask's KilledWorker becomes a one-line NumericalError (no traceback from kdrc sweep)
        with pytest.raises(NumericalError, match="a dask worker died while running a sweep"):
            _plan(work).run(tmp_path / "dask", scheduler=cluster.scheduler.address)
    finally:
        cluster.run_on_scheduler(
            lambda dask_scheduler: setattr(dask_scheduler, "allowed_failures", old)
        )
    assert mark.exists()
    assert not (tmp_path / "dask").exists()
    assert _leftovers(tmp_path / "dask") == []


# ------------------------------------------------------------ damaged files


def _one_line(exc: pytest.ExceptionInfo, *fragments: str) -> None:
    msg = str(exc.value)
    assert len(msg.splitlines()) == 1, msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_an_altered_result_npz_is_refused_by_hash(saved):
    p = saved / "result.npz"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(exc, "result.npz", "changed or damaged")


def test_a_truncated_result_npz_is_refused(saved):
    p = saved / "result.npz"
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(exc, "result.npz", "changed or damaged")


@pytest.mark.parametrize("name", ["result.npz", "values.csv", "metadata.json"])
def test_a_missing_file_is_refused(saved, name):
    (saved / name).unlink()
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(exc, name, "is missing")


# ------------------------------------------------------------ other format versions


def _rewrite_manifest(folder: Path, **changes) -> None:
    m = json.loads((folder / MANIFEST).read_text())
    m.update(changes)
    (folder / MANIFEST).write_text(json.dumps(m))


def _rewrite_spec(folder: Path, version) -> None:
    """Set the format version in result.npz's spec and list the new file's hash."""
    p = folder / "result.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    spec = json.loads(str(arrays["spec"]))
    spec["version"] = version
    arrays["spec"] = np.asarray(json.dumps(spec))
    with open(p, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    m = json.loads((folder / MANIFEST).read_text())
    m["files"]["result.npz"] = hashlib.sha256(p.read_bytes()).hexdigest()
    (folder / MANIFEST).write_text(json.dumps(m))


def test_a_folder_of_a_future_format_version_is_refused(saved):
    _rewrite_spec(saved, FORMAT_VERSION + 1)
    _rewrite_manifest(saved, version=FORMAT_VERSION + 1)
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(
        exc, f"result format version {FORMAT_VERSION + 1}; this kdrc reads version 1", "newer kdrc"
    )


def test_a_spec_of_another_version_is_refused_even_if_the_manifest_says_1(saved):
    _rewrite_spec(saved, 2)
    read_manifest(saved)  # the manifest itself is consistent
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(exc, "result.npz", "result format version 2; this kdrc reads version 1")


@pytest.mark.parametrize("version", [0, "1", 1.0, True, None, [1]])
def test_unknown_format_versions_are_refused(saved, version):
    _rewrite_manifest(saved, version=version)
    with pytest.raises(ResultError) as exc:
        load_result(saved)
    _one_line(exc, "result format version", "this kdrc reads version 1")


def test_cli_reports_another_version_in_one_line(work, saved):
    _rewrite_manifest(saved, version=2)
    res = CliRunner().invoke(app, ["validate", str(saved)])
    assert res.exit_code != 0
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "result format version 2" in err, err


def test_reading_never_writes(saved):
    before = {p.name: p.read_bytes() for p in saved.iterdir()}
    load_result(saved)
    assert {p.name: p.read_bytes() for p in saved.iterdir()} == before
