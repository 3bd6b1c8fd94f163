"""Nothing lost, nothing silently wrong: the sweep store's checksums, repair by --resume, the creation race,
leftovers of killed creations, and ``jaxmm simulate`` into a directory that holds an earlier run.

One tiny sweep (nh,nh, 0.3 s, 6 runs in 3 chunks of 2) is computed once; the damage tests copy it, delete,
truncate or alter its zarr chunk files, and check that reading refuses it naming the chunk and the array, and
that ``--resume`` recomputes exactly the damaged chunks into a store equal, bit for bit, to the untouched one.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from jaxmm import InputError, cli
from jaxmm.studies.sweep import load_spec, parse_spec
from jaxmm.studies.sweep.store import (
    STALE_CREATING_S,
    VARIABLES,
    CorruptError,
    IncompleteError,
    SweepStore,
    open_results,
)

SPEC = textwrap.dedent("""\
    # integrity test sweep
    [sweep]
    system = "nhnh"
    t_final = 0.3
    dt = 1e-3
    chunk_size = 2
    [[axis]]
    key = "gains.K2"
    values = [10.0, 20.0, 40.0, 80.0, 100.0, 120.0]
""")


def run_cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    d = tmp_path_factory.mktemp("integrity")
    path = d / "s.toml"
    path.write_text(SPEC)
    out = d / "untouched"
    rc, _, err = run_cli(["sweep", path, "--out", out, "--no-report", "-q"])
    assert rc == 0, err
    return dict(path=path, out=out, spec=load_spec(path), ds=open_results(out))


@pytest.fixture
def copy(done, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(done["out"], out)
    return out


def chunk_file(out: Path, name: str, i: int) -> Path:
    p = out / "results.zarr" / name / "c" / str(i)
    return p / "0" if p.is_dir() else p  # arrays with a trailing dimension have one more level


def assert_bit_identical(a: Path, b: Path):
    ds_a, ds_b = open_results(a), open_results(b)
    for k in ds_a.data_vars:
        assert ds_a[k].values.tobytes() == ds_b[k].values.tobytes(), k
    for i in range(3):  # the markers, checksums included, are the same too
        assert (a / "chunks" / f"{i:06d}").read_text() == (b / "chunks" / f"{i:06d}").read_text()


# --- what a marker records -------------------------------------------------------------------------------
def test_markers_hold_the_checksum_of_each_array_as_stored(done):
    import zarr

    out, spec = done["out"], done["spec"]
    group = zarr.open_group(out / "results.zarr", mode="r", use_consolidated=False)
    for i in range(spec.n_chunks):
        marker = json.loads((out / "chunks" / f"{i:06d}").read_text())
        sl = spec.chunk_slice(i)
        assert marker["runs"] == [sl.start, sl.stop]
        assert set(marker["sha256"]) == set(VARIABLES)
        for name, digest in marker["sha256"].items():
            a = np.ascontiguousarray(group[name][sl])  # read back with zarr itself, hashed here
            h = hashlib.sha256(f"{a.dtype.str} {a.shape}\n".encode() + a.tobytes()).hexdigest()
            assert h == digest, (i, name)


# --- damage is found and named ---------------------------------------------------------------------------
def test_deleted_chunk_file_is_refused_naming_array_and_chunk(done, copy):
    chunk_file(copy, "final_error", 1).unlink()
    with pytest.raises(CorruptError, match=r"chunk 1 \(runs 2-3\): final_error \(data differs"):
        open_results(copy)
    rc, out, err = run_cli(["report", copy])
    assert rc == 2 and out == "" and err.count("\n") == 1, err
    assert "chunk 1" in err and "final_error" in err and "--resume" in err
    assert not (copy / "report").exists()


def test_truncated_chunk_file_is_refused_naming_array_and_chunk(done, copy):
    p = chunk_file(copy, "outcome", 2)
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    with pytest.raises(CorruptError) as exc:
        open_results(copy)
    msg = str(exc.value)
    assert "chunk 2 (runs 4-5): outcome (cannot be read:" in msg and "chunk 1" not in msg, msg


def test_altered_data_is_refused(done, copy):
    """Valid zarr data that is not what was written (a write from elsewhere, a bit flip caught by nothing else)."""
    import zarr

    arr = zarr.open_group(copy / "results.zarr", mode="r+", use_consolidated=False)["max_lam_dt"]
    arr[0:2] = np.asarray(arr[0:2]) * (1 + 1e-15) + 1e-300
    with pytest.raises(CorruptError, match=r"chunk 0 \(runs 0-1\): max_lam_dt"):
        open_results(copy)


def test_undamaged_store_reads_and_an_old_marker_is_taken_on_trust(done, copy):
    (copy / "chunks" / "000001").write_text("2 4\n")  # what an older jaxmm wrote: no checksums
    chunk_file(copy, "final_error", 1).unlink()  # ... so this goes unseen, as before
    ds = open_results(copy)
    assert np.isnan(ds["final_error"].values[2:4]).all()
    assert SweepStore.open(copy).verify() == {}


def test_unfinished_chunks_read_as_fill_values_not_leftovers(done, copy):
    (copy / "COMPLETE").unlink()
    (copy / "chunks" / "000002").unlink()  # killed between its data and its marker
    ds = open_results(copy, allow_incomplete=True)
    assert (ds["outcome"].values[4:] == -1).all() and np.isnan(ds["max_lam_dt"].values[4:]).all()
    np.testing.assert_array_equal(ds["outcome"].values[:4], done["ds"]["outcome"].values[:4])


# --- repair ----------------------------------------------------------------------------------------------
def test_resume_recomputes_exactly_the_damaged_chunks_bit_identically(done, copy, count_chunks):
    chunk_file(copy, "final_error", 1).unlink()
    p = chunk_file(copy, "outcome", 2)
    p.write_bytes(p.read_bytes()[:5])
    rc, _, err = run_cli(["sweep", done["path"], "--out", copy, "--no-report", "--resume"])
    assert rc == 0, err
    assert sorted(count_chunks) == [1, 2], "the damaged chunks, and only those, are recomputed"
    assert "did not match its chunk markers" in err and "recomputing 2 chunks" in err
    assert_bit_identical(copy, done["out"])


def test_resume_of_an_intact_complete_store_computes_nothing(done, copy, count_chunks):
    rc, _, err = run_cli(["sweep", done["path"], "--out", copy, "--no-report", "-q", "--resume"])
    assert rc == 0, err
    assert count_chunks == []
    assert_bit_identical(copy, done["out"])


def test_merge_finds_damage_and_names_the_shard(done, copy):
    (copy / "SHARDS").write_text("2\n")
    (copy / "COMPLETE").unlink()
    chunk_file(copy, "rate", 1).unlink()
    rc, _, err = run_cli(["sweep", "--merge", copy, "--no-report"])
    assert rc == 1 and "chunk 1" in err and "rate" in err and "shard 2/2 missing chunk 1" in err, err
    assert not (copy / "COMPLETE").exists() and not (copy / "chunks" / "000001").exists()
    rc, _, err = run_cli(["sweep", done["path"], "--out", copy, "--shard", "2/2", "-q"])
    assert rc == 0, err
    rc, _, err = run_cli(["sweep", "--merge", copy, "--no-report"])
    assert rc == 0, err
    assert_bit_identical(copy, done["out"])


# --- spec mismatch and the creation race ------------------------------------------------------------------
def test_a_different_spec_says_so_in_the_first_message(done, copy):
    other = done["path"].with_name("other.toml")
    other.write_text(SPEC.replace("120.0", "130.0"))
    for extra in ([], ["--resume"]):
        rc, _, err = run_cli(["sweep", other, "--out", copy, "-q", *extra])
        assert rc == 2 and "holds a different sweep" in err and str(other) in err and "--resume" not in err, err


def test_the_same_spec_without_resume_is_refused_saying_resume(done, copy):
    rc, _, err = run_cli(["sweep", done["path"], "--out", copy, "-q"])
    assert rc == 2 and "already holds this sweep; pass --resume" in err, err


def _racing(monkeypatch, out, spec):
    """While this process builds its skeleton, another one creates the same store and wins the rename."""
    real = SweepStore._build.__func__
    state = {"first": True}

    def build(cls, d, *a):
        real(cls, d, *a)
        if state.pop("first", False):
            assert SweepStore._create(out, spec, 1e-3, None, None)  # the other process, start to finish

    monkeypatch.setattr(SweepStore, "_build", classmethod(build))


def test_loser_of_the_creation_race_is_refused(tmp_path, monkeypatch):
    spec, out = parse_spec(SPEC, "s.toml"), tmp_path / "out"
    _racing(monkeypatch, out, spec)
    with pytest.raises(InputError, match="just created by another process running the same sweep; pass --resume"):
        SweepStore.create_or_resume(out, spec, resume=False, dt_used=1e-3)
    assert [p.name for p in tmp_path.iterdir()] == ["out"], "the loser's skeleton was left behind"


def test_a_shard_losing_the_race_joins(tmp_path, monkeypatch):
    spec, out = parse_spec(SPEC, "s.toml"), tmp_path / "out"
    _racing(monkeypatch, out, spec)
    store = SweepStore.create_or_resume(out, spec, resume=False, dt_used=1e-3, join=True)
    assert store.dir == out and (out / "spec.toml").read_text() == spec.text


def test_a_new_store_is_built_while_the_first_chunks_compute(done, tmp_path):
    """run_sweep into a new directory builds the store once the chunks are under way (that its set-up overlaps
    them is timing, not checked here), before any chunk is written; ``meanwhile`` runs once, after it, in the
    calling thread; the store equals, bit for bit, one created before computing (--resume into an empty store)."""
    import threading

    from jaxmm.studies.sweep.run import run_sweep

    spec, out, seen = done["spec"], tmp_path / "new", []
    caller = threading.current_thread()

    def meanwhile():
        seen.append(((out / "spec.toml").is_file(), sorted(p.name for p in (out / "chunks").iterdir()),
                     threading.current_thread() is caller))  # fmt: skip

    run_sweep(spec, out, progress=False, meanwhile=meanwhile)
    assert seen == [(True, [], True)]
    first = tmp_path / "first"  # the store made before any chunk runs: an empty one, then --resume
    SweepStore.create_or_resume(first, spec, resume=False, dt_used=done["ds"].attrs["dt_used"])
    run_sweep(spec, first, progress=False, resume=True)
    assert_bit_identical(out, first)
    assert_bit_identical(out, done["out"])


def test_losing_the_creation_race_while_computing_is_refused_and_writes_nothing(tmp_path, monkeypatch):
    """The store of a new directory is built after the chunks start: where another process created it in the
    meantime, the sweep is refused as before (InputError saying --resume) and writes no chunk into the other's."""
    from jaxmm.studies.sweep.run import run_sweep

    spec, out = parse_spec(SPEC, "s.toml"), tmp_path / "out"
    _racing(monkeypatch, out, spec)
    with pytest.raises(InputError, match="just created by another process running the same sweep; pass --resume"):
        run_sweep(spec, out, progress=False)
    assert list((out / "chunks").iterdir()) == [] and not (out / "COMPLETE").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["out"], "the loser's skeleton was left behind"


@pytest.mark.slow
def test_two_identical_sweeps_started_at_once(tmp_path):
    """Two real processes into one new directory: one runs, the other is refused (exit 2), whoever wins."""
    path = tmp_path / "s.toml"
    path.write_text(SPEC)
    out = tmp_path / "out"
    code = "import sys; from jaxmm.cli import main; raise SystemExit(main())"
    argv = [sys.executable, "-c", code, "sweep", str(path), "--out", str(out), "--no-report", "-q"]
    procs = [subprocess.Popen(argv, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    res = sorted((p.wait(timeout=600), p.stderr.read()) for p in procs)
    assert [rc for rc, _ in res] == [0, 2], res
    assert "--resume" in res[1][1] and ("already holds this sweep" in res[1][1] or "just created" in res[1][1])
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_leftovers_of_killed_creations_are_cleaned_up(tmp_path):
    spec, out = parse_spec(SPEC, "s.toml"), tmp_path / "out"
    host = socket.gethostname()
    # a creating process killed outright (SIGKILL: no finally runs) leaves its sibling behind
    code = (f"import os; os.makedirs({str(tmp_path)!r} + f'/.out.creating-{{os.getpid()}}@{host}-dead/chunks'); "
            "os._exit(9)")  # fmt: skip
    assert subprocess.run([sys.executable, "-c", code]).returncode == 9
    live = tmp_path / f".out.creating-{os.getpid()}@{host}-live"  # this process: alive, fresh
    foreign = tmp_path / ".out.creating-1@elsewhere.example-fresh"  # another host: cannot tell, fresh
    stale = tmp_path / ".out.creating-1@elsewhere.example-stale"  # another host, old
    legacy = tmp_path / ".out.creating-0123456789ab"  # an older jaxmm's name, old
    other = tmp_path / ".other.creating-1@elsewhere.example-x"  # another directory's: not ours to touch
    for p in (live, foreign, stale, legacy, other):
        p.mkdir()
    old = time.time() - STALE_CREATING_S - 60
    for p in (stale, legacy, other):
        os.utime(p, (old, old))
    SweepStore.create_or_resume(out, spec, resume=False, dt_used=1e-3)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["out", live.name, foreign.name, other.name]), left


# --- jaxmm simulate into a directory that holds an earlier run -----------------------------------------------
def simulate(system, out, *extra):
    return run_cli(["simulate", "--system", system, "--t-final", "0.05", "--out", out, "-q", *extra])


@pytest.fixture(scope="module")
def earlier(tmp_path_factory):
    """A directory holding an (nh,h) run and a file of the user's."""
    out = tmp_path_factory.mktemp("sim") / "run"
    rc, _, err = simulate("nhh", out)
    assert rc == 0, err
    (out / "notes.txt").write_text("mine")
    return out


def listing(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in d.iterdir()}


def test_simulate_into_an_earlier_run_is_refused(earlier, monkeypatch):
    before = listing(earlier)
    monkeypatch.setattr("jaxmm.Simulator.run", lambda *a, **k: pytest.fail("computed"))
    rc, out, err = simulate("nhnh", earlier)
    assert rc == 2 and out == "" and err.count("\n") == 1, err
    info = json.loads((earlier / "run.json").read_text())
    assert "holds an earlier run (a nhh dynamic run" in err and "--force" in err
    for name in [info["files"]["trajectory"], *info["files"]["figures"], "run.json"]:
        assert name in err
    assert listing(earlier) == before


def test_force_replaces_exactly_the_earlier_runs_files(earlier, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(earlier, d)
    old = json.loads((d / "run.json").read_text())
    rc, _, err = simulate("nhnh", d, "--force")
    assert rc == 0, err
    new = json.loads((d / "run.json").read_text())
    assert new["system"] == "nhnh" and sorted(new["replaced"]) == sorted(
        [old["files"]["trajectory"], *old["files"]["figures"], "run.json"]
    )
    want = {"notes.txt", "run.json", new["files"]["trajectory"], *new["files"]["figures"]}
    assert set(p.name for p in d.iterdir()) == want, "an nhh figure was left beside the nhnh run"
    assert (d / "notes.txt").read_text() == "mine"


def test_a_directory_without_run_json_is_used_unless_a_file_would_be_replaced(tmp_path, monkeypatch):
    class Ran(BaseException):
        pass

    def ran(*a, **k):
        raise Ran

    monkeypatch.setattr("jaxmm.Simulator.run", ran)
    d = tmp_path / "d"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(Ran):  # unrelated files only: the run goes ahead beside them
        simulate("nhh", d)
    (d / "trajectory.npz").write_bytes(b"an interrupted run's, or someone else's")
    rc, _, err = simulate("nhh", d)
    assert rc == 2 and "no run.json but already holds trajectory.npz" in err and "--force" in err, err
    with pytest.raises(Ran):
        simulate("nhh", d, "--force")
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt", "trajectory.npz"]  # nothing removed before the run


def test_incomplete_error_is_still_an_input_error():
    assert issubclass(IncompleteError, InputError) and issubclass(CorruptError, InputError)
