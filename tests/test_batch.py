"""batch: a folder of recordings on a local Dask cluster, resumable, failures listed, summary.csv; the CLI."""

import csv
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from dualgrasp_fg import batch, load_model, save_recording
from dualgrasp_fg.batch import SUMMARY_COLUMNS, BatchError, find_recordings, output_folders, reconstruct_many

N_GOOD = 20


def _simulate(folder: Path, seeds) -> list[Path]:
    from drivers.sim import simulate

    paths = []
    for s in seeds:
        p = folder / f"bottle_{s:02d}.h5"
        save_recording(simulate("bottle", seed=s, rate=25.0, grasps=4), p)  # ~12 s, ~290 frames
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """20 small simulated recordings and one corrupt file (random bytes under an .h5 name)."""
    folder = tmp_path_factory.mktemp("lab")
    _simulate(folder, range(N_GOOD))
    (folder / "broken.h5").write_bytes(os.urandom(4096))
    (folder / "notes.txt").write_text("not a recording")  # an unknown extension: not taken from a folder
    return folder


def _summary(out: Path) -> list[dict]:
    with open(out / "summary.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == SUMMARY_COLUMNS
        return list(reader)


def _mtimes(out: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/MODEL.json")}


def test_a_folder_on_a_local_cluster_then_resumed(lab, tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "models"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                                  silence_logs=40) as cluster, distributed.Client(cluster) as client:
        first = reconstruct_many(lab, out, method="svd", client=client)
        names = [Path(r.recording).name for r in first]  # in the folder's (sorted) order
        assert names == [f"bottle_{s:02d}.h5" for s in range(N_GOOD)] + ["broken.h5"]
        by_name = {Path(r.recording).name: r for r in first}
        bad = by_name.pop("broken.h5")
        assert bad.status == "failed" and bad.model is None
        assert "broken.h5" in bad.error and "not a readable HDF5 file" in bad.error and "\n" not in bad.error
        assert all(r.status == "ok" and r.error is None for r in by_name.values()), [r.error for r in by_name.values()]
        for name, r in by_name.items():
            m = load_model(out / Path(name).stem / "MODEL.json")
            assert r.model == str(out / Path(name).stem / "MODEL.json") and m.method == "svd"
            assert m.meta["batch_warnings"] == [] and len(m.meta["recording_fingerprint"]) == 16
            assert r.grasps == len(m.grasps) > 0 and r.frames > 200 and r.final_position_error_m < 0.05
            assert r.final_pose_nees is None  # the baseline has no covariance
        assert not (out / "broken").exists()
        rows = _summary(out)
        assert len(rows) == N_GOOD + 1
        assert {r["status"] for r in rows if r["recording"].endswith("broken.h5")} == {"failed"}
        assert sum(r["status"] == "ok" for r in rows) == N_GOOD
        row = next(r for r in rows if r["recording"].endswith("bottle_03.h5"))
        assert row["method"] == "svd" and row["warnings"] == "0" and row["error"] == ""
        assert float(row["final_position_error_m"]) == pytest.approx(by_name["bottle_03.h5"].final_position_error_m,
                                                                     rel=1e-5)
        before = _mtimes(out)
        assert len(before) == N_GOOD

        second = reconstruct_many(lab, out, method="svd", client=client)
    assert _mtimes(out) == before  # nothing rewritten
    again = {Path(r.recording).name: r for r in second}
    assert again.pop("broken.h5").status == "failed"
    assert {r.status for r in again.values()} == {"skipped"}
    for name, r in again.items():  # the same figures, rebuilt from the files
        assert r.pipeline_seconds == by_name[name].pipeline_seconds
        assert r.final_x_m == by_name[name].final_x_m and r.warnings == 0
    assert sum(r["status"] == "skipped" for r in _summary(out)) == N_GOOD


def test_graph_serially_warnings_counted_and_kept(lab, tmp_path, monkeypatch, capsys):
    """Serial (client=None), the graph's NEES in the row; the warnings a reconstruction raised are counted and
    survive a resumed run; the progress bar is on stderr."""
    import dualgrasp_fg.pipeline as pipeline

    src = tmp_path / "recs"
    src.mkdir()
    for s in (0, 1):
        shutil.copy(lab / f"bottle_{s:02d}.h5", src)
    real = pipeline.reconstruct

    def noisy(rec, method, **kw):
        warnings.warn("a stand-in GraphWarning", UserWarning, stacklevel=2)
        return real(rec, method, **kw)

    monkeypatch.setattr(pipeline, "reconstruct", noisy)
    out = tmp_path / "out"
    seen = []
    res = reconstruct_many(src, out, method="graph", progress=True, on_result=seen.append)
    assert "batch graph" in capsys.readouterr().err and len(seen) == 2
    assert [r.status for r in res] == ["ok", "ok"]
    assert all(r.warnings == 1 and 0 < r.final_pose_nees < 200 for r in res)
    assert load_model(res[0].model).meta["batch_warnings"] == ["UserWarning: a stand-in GraphWarning"]
    again = reconstruct_many(src, out, method="graph")
    assert [(r.status, r.warnings) for r in again] == [("skipped", 1), ("skipped", 1)]
    assert [r.final_pose_nees for r in again] == [r.final_pose_nees for r in res]


def test_a_killed_write_leaves_no_model_and_the_next_run_makes_it(lab, tmp_path, monkeypatch):
    import dualgrasp_fg._output as output

    src = tmp_path / "recs"
    src.mkdir()
    shutil.copy(lab / "bottle_04.h5", src)
    out = tmp_path / "out"

    def killed(path):
        raise KeyboardInterrupt  # as a Ctrl-C between writing the model and renaming it into place

    monkeypatch.setattr(output, "_fsync", killed)
    with pytest.raises(KeyboardInterrupt):
        reconstruct_many(src, out, method="svd")
    monkeypatch.undo()
    assert list((out / "bottle_04").iterdir()) == []  # neither a model nor its temporary file
    (out / "bottle_04" / ".MODEL.json.x1.part.json").write_text("{")  # as a SIGKILL would leave it
    [r] = reconstruct_many(src, out, method="svd")
    assert r.status == "ok" and [p.name for p in (out / "bottle_04").iterdir()] == ["MODEL.json"]


def test_a_model_that_is_not_this_recordings_is_kept_unless_force(lab, tmp_path):
    src = tmp_path / "recs"
    src.mkdir()
    shutil.copy(lab / "bottle_05.h5", src)
    out = tmp_path / "out"
    [first] = reconstruct_many(src, out, method="svd")
    [other] = reconstruct_many(src, out, method="graph")
    assert other.status == "failed" and "holds a svd model, not graph" in other.error and "--force" in other.error
    model = out / "bottle_05" / "MODEL.json"
    model.write_text(model.read_text()[:1000])  # a file cut short by hand
    [cut] = reconstruct_many(src, out, method="svd")
    assert cut.status == "failed" and "is not a valid model" in cut.error
    shutil.copy(lab / "bottle_06.h5", src / "bottle_05.h5")  # other data under the same name
    [forced] = reconstruct_many(src, out, method="svd", force=True)
    assert forced.status == "ok" and forced.final_x_m != first.final_x_m
    [skipped] = reconstruct_many(src, out, method="svd")
    assert skipped.status == "skipped"
    shutil.copy(lab / "bottle_07.h5", src / "bottle_05.h5")
    [changed] = reconstruct_many(src, out, method="svd")
    assert changed.status == "failed" and "other data than this recording" in changed.error


def test_finding_recordings(lab, tmp_path):
    found = find_recordings(lab)
    assert len(found) == N_GOOD + 1 and all(p.is_absolute() and p.suffix == ".h5" for p in found)
    assert find_recordings([str(lab / "bottle_0*.h5"), lab / "bottle_01.h5"]) == [
        (lab / f"bottle_{s:02d}.h5").resolve() for s in range(10)]  # each once
    assert find_recordings(str(lab / "*.txt")) == [(lab / "notes.txt").resolve()]  # a pattern takes what it names
    with pytest.raises(BatchError, match="lies inside the output folder"):
        find_recordings(lab, exclude=lab)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="no recordings in .*empty"):
        find_recordings(tmp_path / "empty")
    with pytest.raises(BatchError, match="no such folder or file, and no file matches"):
        find_recordings(tmp_path / "nowhere*.c3d")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with pytest.raises(BatchError, match="would both write .*bottle_00"):
        output_folders([tmp_path / "a" / "bottle_00.h5", tmp_path / "b" / "bottle_00.c3d"], tmp_path / "out")
    with pytest.raises(BatchError, match="unknown method 'nope'"):
        reconstruct_many(lab, tmp_path / "o", method="nope")
    with pytest.raises(BatchError, match="its folder .* does not exist"):
        reconstruct_many(lab / "bottle_00.h5", tmp_path / "missing" / "o", method="svd")


def test_the_command_line(lab, tmp_path, capsys):
    from dualgrasp_fg.cli import main

    src = tmp_path / "recs"
    src.mkdir()
    shutil.copy(lab / "bottle_08.h5", src)
    shutil.copy(lab / "broken.h5", src)
    out = tmp_path / "out"
    # the command's own local cluster: two worker processes (the recordings' paths and the task travel to them)
    assert main(["batch", str(src), "--method", "svd", "--out", str(out), "--workers", "2", "--quiet"]) == 1
    cap = capsys.readouterr()
    failed = [line for line in cap.err.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 1 and "broken.h5: not a readable HDF5 file" in failed[0]
    assert failed[0].count(str(src / "broken.h5")) == 1
    assert "2 recordings: 1 reconstructed, 0 skipped (finished earlier), 1 failed" in cap.out
    assert main(["batch", str(src / "bottle_*.h5"), "--method", "svd", "--out", str(out), "--serial"]) == 0
    assert "1 recordings: 0 reconstructed, 1 skipped" in capsys.readouterr().out
    # the same model as `dualgrasp reconstruct` writes (one pipeline), with the batch's warnings beside
    single = tmp_path / "single.json"
    assert main(["reconstruct", str(src / "bottle_08.h5"), "--method", "svd", "--out", str(single), "--quiet"]) == 0
    a, b = load_model(single), load_model(out / "bottle_08" / "MODEL.json")
    assert (a.world_T_object == b.world_T_object).all() and len(a.grasps) == len(b.grasps)
    assert a.meta["recording_fingerprint"] == b.meta["recording_fingerprint"] and "batch_warnings" in b.meta
    for argv in (["--serial", "--scheduler", "tcp://127.0.0.1:1"], ["--serial", "--workers", "2"],
                 ["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"]):
        with pytest.raises(SystemExit) as e:
            main(["batch", str(src), "--method", "svd", "--out", str(out), *argv])
        assert e.value.code == 2
    assert main(["batch", str(tmp_path / "none*.h5"), "--method", "svd", "--out", str(out), "--serial"]) == 1
    assert "no file matches it" in capsys.readouterr().err
    assert main(["batch", str(src), "--method", "svd", "--out", str(out), "--layout", str(tmp_path / "L.toml")]) == 1
    err = capsys.readouterr().err
    assert "L.toml: layout file not found" in err and "dask:" not in err  # before any cluster or work


_NO_DASK = "import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None\n"


def test_without_dask_batch_says_what_to_install_and_serial_still_works(lab, tmp_path):
    src = tmp_path / "recs"
    src.mkdir()
    shutil.copy(lab / "bottle_09.h5", src)
    code = _NO_DASK + (
        "import dualgrasp_fg, dualgrasp_fg.batch\n"
        "from dualgrasp_fg.cli import main\n"
        f"rc = main(['batch', {str(src)!r}, '--method', 'svd', '--out', {str(tmp_path / 'out')!r}, '--quiet'])\n"
        "assert rc == 1, rc\n"
        f"rc = main(['batch', {str(src)!r}, '--method', 'svd', '--out', {str(tmp_path / 'out')!r}, '--serial'])\n"
        "assert 'distributed' not in sys.modules or sys.modules['distributed'] is None\n"
        "print('RC', rc)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr
    assert "RC 0" in r.stdout
    assert r.stderr.strip().count("\n") == 0 and "pip install 'dualgrasp_fg[bench]'" in r.stderr, r.stderr
    assert (tmp_path / "out" / "bottle_09" / "MODEL.json").is_file()
    assert batch.count_statuses([]) == {"ok": 0, "skipped": 0, "failed": 0}


def _dying_task(recording, folder, **kw):
    if Path(recording).stem == "bottle_11":
        raise MemoryError("the worker ran out of memory")  # stands for a worker that died with the task
    return batch.reconstruct_one(recording, folder, kw["method"])


def test_a_task_that_dies_on_its_worker_fails_only_its_recording(lab, tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    src = tmp_path / "recs"
    src.mkdir()
    for s in (10, 11):
        shutil.copy(lab / f"bottle_{s:02d}.h5", src)
    monkeypatch.setattr(batch, "_task", _dying_task)
    with distributed.Client(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                            silence_logs=40) as client:
        ok, dead = reconstruct_many(src, tmp_path / "out", method="svd", client=client)
    assert ok.status == "ok" and dead.status == "failed" and dead.recording.endswith("bottle_11.h5")
    assert dead.error.startswith("the Dask task failed: internal error: MemoryError: the worker ran out of memory")
    assert [r["status"] for r in _summary(tmp_path / "out")] == ["ok", "failed"]
