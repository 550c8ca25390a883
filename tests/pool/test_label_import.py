"""People's labels, protected: copied into the experiment's store with their sha256 and
checked before training; an import that accounts for every file and refuses one that
labels nothing; empty files warned about; corrections recorded with their history."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import Budget, RoundPlan, add_frames, create_experiment, export_queries, import_labels, open_db, run_round, transaction

from plain_sql import dump, q
from pool_driver import DeterministicBackend, frame_rows

CAR = "Car 0.00 0 -1.57 100.0 150.0 200.0 250.0 1.50 1.60 3.90 1.00 1.70 20.00 -1.57\n"
VAN = CAR.replace("Car", "Van", 1)


@pytest.fixture
def waiting(tmp_path):
    """Experiment 'e' whose frame keys are ``<split>/<id>`` (as a real experiment's are),
    round 1 waiting for the labels of 3 frames: (url, engine, keys, tmp_path)."""
    url = f"sqlite:///{tmp_path}/pool.sqlite"
    rows = [{**r, "key": f"{r['split']}/{r['key']}"} for r in frame_rows(n_labeled=4, n_pool=10, n_test=2)]
    engine = open_db(url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 7, {"test": True})
    with transaction(engine) as session:
        add_frames(session, "e", rows)
    backend = DeterministicBackend(tmp_path / "work")
    run_round(engine, "e", backend)
    run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3), label_source="people"))
    keys = export_queries(engine, "e")["key"].tolist()
    yield url, engine, keys, tmp_path
    engine.dispose()


def write(folder: Path, key: str, text: str) -> Path:
    path = folder / f"{key}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def test_an_import_copies_each_file_with_its_sha256_and_training_reads_the_copy(waiting):
    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    user_files = [write(labels, k, CAR * (i + 1)) for i, k in enumerate(keys)]
    result = import_labels(engine, "e", labels, store=store)
    assert (result.imported, result.missing, result.status) == (keys, [], "labeled")
    for i, k in enumerate(keys):
        path, digest, n = q(url, "SELECT label_path, label_sha256, n_boxes FROM frames WHERE key = ?", k)[0]
        assert digest == sha(CAR * (i + 1)) and n == i + 1
        assert path == str((store / f"{k}.{digest[:16]}.txt").resolve())
        assert Path(path).read_text() == CAR * (i + 1)
    assert q(url, "SELECT kind, round_index, n_boxes, source FROM label_files ORDER BY id") == [
        ("import", 1, i + 1, str(user_files[i].absolute())) for i in range(3)]

    # Editing the user's own file afterwards changes nothing: the round trains from the
    # copies, which still verify.
    user_files[0].write_text("")
    backend = DeterministicBackend(tmp / "work")
    done = run_round(engine, "e", backend)
    assert (done.status, done.boxes_acquired) == ("done", 6)
    trained = [c for c in backend.calls if c[0] == "train"]
    assert trained == [("train", 1)]


def test_a_changed_copy_stops_the_next_training_with_one_line(waiting, capsys):
    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    for k in keys:
        write(labels, k, CAR)
    import_labels(engine, "e", labels, store=store)
    (copy,) = q(url, "SELECT label_path FROM frames WHERE key = ?", keys[1])[0]
    Path(copy).write_text(CAR * 5)
    before = dump(url)
    with pytest.raises(AlworkError, match=rf"label file {copy} of frame {keys[1]} has changed since it was "
                                          r"imported \(sha256 [0-9a-f]{12}\.\.\. != [0-9a-f]{12}\.\.\.\)"):
        run_round(engine, "e", DeterministicBackend(tmp / "work"))
    after = dump(url)
    assert {k: v for k, v in after.items() if k != "locks"} == {k: v for k, v in before.items() if k != "locks"}
    assert q(url, "SELECT status FROM rounds WHERE round_index = 1") == [("labeled",)]
    Path(copy).unlink()
    with pytest.raises(AlworkError, match=rf"label file {copy} of frame {keys[1]} is missing"):
        run_round(engine, "e", DeterministicBackend(tmp / "work"))


def test_an_empty_label_file_is_imported_with_a_warning(waiting, capsys, monkeypatch):
    url, engine, keys, tmp = waiting
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "runs"))
    labels = tmp / "labels"
    write(labels, keys[0], "")
    write(labels, keys[1], "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n")
    write(labels, keys[2], CAR)
    engine.dispose()
    assert main(["import-labels", "e", str(labels), "--db", url]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("e round 1: imported the labels of 3 frames; every query is labeled")
    assert err == (f"warning: 2 imported label file(s) hold no object (first: {keys[0]}.txt); if those frames "
                   f"do show vehicles, fix the files and run: alwork import-labels e {labels} --correct\n")
    # The default store is the experiment's runs folder.
    (path,) = q(url, "SELECT label_path FROM frames WHERE key = ?", keys[0])[0]
    assert Path(path).parent == (tmp / "runs" / "e" / "labels" / keys[0]).parent.resolve()


def test_an_import_that_matches_nothing_says_what_the_folder_held_and_exits_1(waiting, capsys, monkeypatch):
    url, engine, keys, tmp = waiting
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "runs"))
    engine.dispose()
    never = "pool/000013"  # a pool frame the round did not query
    assert never not in keys
    cases = {
        "empty": ({}, "it holds no .txt file"),
        # The exported frame ids without their split folder.
        "flat": ({k.rsplit("/", 1)[1]: CAR for k in keys},
                 f"3 files lie directly in the folder (first: {sorted(keys)[0].rsplit('/', 1)[1]}.txt), but each "
                 "label file belongs in its frame key's subfolder"),
        "never queried": ({never: CAR}, f"1 file for frames that round 1 did not query (first: {never}.txt)"),
        "no such frame": ({"pool/999999": CAR, "notes": "hi"}, "2 files naming no frame of the experiment"),
    }
    before = dump(url)
    for name, (files, message) in cases.items():
        labels = tmp / name
        labels.mkdir()
        for k, text in files.items():
            write(labels, k, text)
        assert main(["import-labels", "e", str(labels), "--db", url]) == 1, name
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and "Traceback" not in err, err
        assert err.startswith(f"error: e: no label file in {labels} matched 3 frames of round 1 waiting for "
                              f"labels (first: {keys[0]}.txt): "), err
        assert message in err, (name, err)
        assert dump(url) == before, name
    assert not (tmp / "runs").exists()  # a refused import copies nothing


def test_the_same_frame_twice_is_reported_and_a_repeat_that_adds_nothing_is_refused(waiting):
    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    write(labels, keys[0], CAR)
    first = import_labels(engine, "e", labels, store=store)
    assert (first.imported, first.missing) == ([keys[0]], keys[1:])
    before = dump(url)
    with pytest.raises(AlworkError, match=rf"1 file already imported unchanged \(first: {keys[0]}\.txt\)"):
        import_labels(engine, "e", labels, store=store)
    write(labels, keys[0], VAN * 2)  # changed: not replaced without --correct
    with pytest.raises(AlworkError, match="1 file differ from the labels already imported for those frames "
                                          rf"\(first: {keys[0]}\.txt\); to replace them, import again with --correct"):
        import_labels(engine, "e", labels, store=store)
    assert dump(url) == before
    # With new files beside it, the import goes on and reports the one it left.
    write(labels, keys[1], CAR)
    second = import_labels(engine, "e", labels, store=store)
    assert (second.imported, second.differing, second.missing) == ([keys[1]], [keys[0]], [keys[2]])
    assert q(url, "SELECT n_boxes FROM frames WHERE key = ?", keys[0]) == [(1,)]


def test_a_correction_replaces_the_labels_and_keeps_the_history(waiting):
    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    write(labels, keys[0], "")  # the labeler missed the vehicles
    for k in keys[1:]:
        write(labels, k, CAR)
    import_labels(engine, "e", labels, store=store)
    done = run_round(engine, "e", DeterministicBackend(tmp / "work"))
    assert (done.status, done.boxes_acquired) == ("done", 2)
    (old_copy, boxes_before) = q(url, "SELECT f.label_path, r.boxes_labeled FROM frames f, rounds r "
                                      "WHERE f.key = ? AND r.round_index = 1", keys[0])[0]

    with pytest.raises(AlworkError, match=r"round 1 is 'done'\); to replace labels already imported, add --correct"):
        import_labels(engine, "e", labels, store=store)
    write(labels, keys[0], CAR * 3)
    fixed = import_labels(engine, "e", labels, store=store, correct=True)
    assert (fixed.imported, fixed.corrected, fixed.unchanged) == ([], [keys[0]], sorted(keys[1:]))
    # The frame's box count and the labeled set's follow; the round's acquisition keeps
    # what it trained with, and the history both files.
    assert q(url, "SELECT n_boxes, label_sha256 FROM frames WHERE key = ?", keys[0]) == [(3, sha(CAR * 3))]
    assert q(url, "SELECT boxes_labeled, boxes_acquired FROM rounds WHERE round_index = 1") == [(boxes_before + 3, 2)]
    fid = q(url, "SELECT id FROM frames WHERE key = ?", keys[0])[0][0]
    assert q(url, "SELECT kind, round_index, sha256, n_boxes FROM label_files WHERE frame_id = ? ORDER BY id", fid) == [
        ("import", 1, sha(""), 0), ("correction", 1, sha(CAR * 3), 3)]
    assert Path(old_copy).read_text() == ""  # the copy round 1 trained on is kept
    # The next round trains on the corrected copy, which verifies.
    nxt = run_round(engine, "e", DeterministicBackend(tmp / "work"), RoundPlan("mi", Budget("frames", 2)))
    assert nxt.status == "done" and nxt.boxes_labeled == sum(n for (n,) in q(
        url, "SELECT n_boxes FROM frames WHERE split = 'labeled'"))


def test_a_correction_before_training_updates_the_rounds_counts(waiting):
    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    for k in keys:
        write(labels, k, CAR)
    import_labels(engine, "e", labels, store=store)
    write(labels, keys[2], CAR * 4)
    fixed = import_labels(engine, "e", labels, store=store, correct=True)
    assert (fixed.corrected, fixed.status) == ([keys[2]], "labeled")
    assert q(url, "SELECT frames_acquired, boxes_acquired FROM rounds WHERE round_index = 1") == [(3, 6)]
    assert q(url, "SELECT a.n_boxes FROM acquisitions a JOIN frames f ON f.id = a.frame_id WHERE f.key = ?",
             keys[2]) == [(4,)]
    assert run_round(engine, "e", DeterministicBackend(tmp / "work")).boxes_acquired == 6


def test_training_samples_read_the_frames_label_path(tmp_path):
    """The detector backend encodes a frame with the labels its label_path names, not the
    data set's own file."""
    from alwork.backends.detector import DetectorBackend
    from alwork.pool.store import FrameRef
    from alwork.config.settings import Settings
    from alwork.sim import write_dataset

    split = tmp_path / "set"
    write_dataset(split, "highway", 1, seed=3)
    own = (split / "training" / "label_2" / "000000.txt").read_text()
    copy = tmp_path / "copy.txt"
    copy.write_text("")
    backend = DetectorBackend(Settings(), tmp_path / "runs" / "e")
    ref = FrameRef(1, "set/000000", str(split), "sim", "highway", "labeled", 0, None, 0)
    from_data, from_copy = backend.samples([ref, ref._replace(label_path=str(copy))])
    assert own.count("Car") >= 1 and len(from_data.boxes) >= 1
    assert from_copy.boxes.shape == (0, 7)
    np.testing.assert_array_equal(from_copy.bev, from_data.bev)


def test_an_import_that_fails_while_recording_leaves_no_copy_and_no_row(waiting, monkeypatch):
    import alwork.pool.labels as labels_module

    url, engine, keys, tmp = waiting
    labels, store = tmp / "labels", tmp / "store"
    for k in keys:
        write(labels, k, CAR)
    before = dump(url)

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(labels_module, "record_labeling", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        import_labels(engine, "e", labels, store=store)
    assert {k: v for k, v in dump(url).items() if k != "locks"} == {
        k: v for k, v in before.items() if k != "locks"}
    assert [p for p in store.rglob("*") if p.is_file()] == []
    monkeypatch.undo()
    assert import_labels(engine, "e", labels, store=store).status == "labeled"
    files = sorted(p.name for p in store.rglob("*") if p.is_file())
    assert len(files) == 3 and not any(name.endswith(".tmp") for name in files)
