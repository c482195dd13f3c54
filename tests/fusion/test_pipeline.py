"""``fillmass estimate``: the submission CSV, the cache (re-run, corrupt entries, SIGKILL at five
points), the lock, bad recordings, and Dask runs (2 local workers; workers killed mid-task)."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.scores import SUBMISSION_COLUMNS, read_submission

REPO = Path(__file__).resolve().parents[2]
N = 6


@pytest.fixture(scope="session")
def audio_model() -> Path:
    """The shipped audio model (FILLMASS_TEST_AUDIO_MODEL overrides it, for a model folder
    being converted)."""
    return Path(os.environ.get("FILLMASS_TEST_AUDIO_MODEL", REPO / "assets" / "audio_model"))


@pytest.fixture(scope="session")
def tiny_set(tmp_path_factory) -> Path:
    """Six small synthetic recordings (quarter resolution, 2 frames, 2-3 s of sound)."""
    from fusion.synth import SynthConfig, synthesize_recordings

    root = tmp_path_factory.mktemp("pipeline") / "set"
    synthesize_recordings(root, SynthConfig(n=N, seed=11, scale=0.25, n_frames=2, audio_duration=(2.0, 3.0)),
                          progress=False, workers=1)
    return root


def _estimate(root, out, model, *extra) -> int:
    return main(["estimate", str(root), "--out", str(out), "--audio-model", str(model), "--no-progress", *extra])


def _report(out: Path) -> dict:
    return json.loads(out.with_name(out.stem + ".report.json").read_text())


def _rows_without_time(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    t = rows[0].index("Execution time")
    return [r[:t] + r[t + 1:] for r in rows]


@pytest.fixture(scope="session")
def clean_run(tiny_set, audio_model, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "submission.csv"
    assert _estimate(tiny_set, out, audio_model) == 0
    return out


def test_estimate_writes_the_official_submission(clean_run, tiny_set):
    with open(clean_run, newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header) == SUBMISSION_COLUMNS
    rows = read_submission(clean_run)  # every range and code checked
    assert sorted(rows, key=int) == [str(i) for i in range(N)]
    rep = _report(clean_run)
    assert sorted(rep["computed"]) == [f"{i:06d}" for i in range(N)] and not rep["bad"]
    for rid, r in rep["recordings"].items():
        row = rows[str(int(rid))]
        assert row["Filling type"] in (0, 1, 2, 3) and row["Filling level"] in (0, 1, 2)
        assert sum(row[c] for c in ("None", "Pasta", "Rice", "Water")) == pytest.approx(1, abs=2e-4)
        assert row["Execution time"] > 0
        assert row["Container mass"] == -1 and r["tasks"]["container mass"]["status"] == "failed"
        cap = r["tasks"]["capacity"]
        if cap["status"] == "ok":
            assert row["Container capacity"] >= 0 and row["Filling mass"] >= 0  # (0.000 mL: a degenerate fit)
        else:  # never a prior: -1 and the reason
            assert row["Container capacity"] == -1 and row["Filling mass"] == -1 and cap["reason"]


def test_rerun_redoes_nothing_and_a_corrupt_entry_is_recomputed(clean_run, tiny_set, audio_model, tmp_path):
    out = tmp_path / "s.csv"
    shutil.copytree(clean_run.with_name(clean_run.name + ".cache"), tmp_path / "s.csv.cache")
    assert _estimate(tiny_set, out, audio_model) == 0
    rep = _report(out)
    assert rep["computed"] == [] and len(rep["cached"]) == N
    assert out.read_bytes() == clean_run.read_bytes()  # cached rows keep their times
    entry = tmp_path / "s.csv.cache" / "000002.json"
    doc = json.loads(entry.read_text())
    doc["result"]["row"]["Filling type"] = 2 if doc["result"]["row"]["Filling type"] != 2 else 1  # tampered
    entry.write_text(json.dumps(doc))
    (tmp_path / "s.csv.cache" / "000004.json").write_text('{"format": "fillmass-pipe')  # truncated
    assert _estimate(tiny_set, out, audio_model) == 0
    rep = _report(out)
    assert sorted(rep["computed"]) == ["000002", "000004"] and sorted(rep["corrupt"]) == ["000002", "000004"]
    assert _rows_without_time(out) == _rows_without_time(clean_run)


def test_a_second_run_on_the_same_output_is_refused(tiny_set, audio_model, tmp_path, capsys):
    from fusion.pipeline import _OutputLock

    out = tmp_path / "s.csv"
    with _OutputLock(out):
        assert _estimate(tiny_set, out, audio_model) == 2
    assert "another `fillmass estimate`" in capsys.readouterr().err
    assert not out.exists()


def test_bad_recordings_are_reported_and_never_reuse_another_recordings_data(tiny_set, audio_model, tmp_path,
                                                                             clean_run, capsys):
    root = tmp_path / "set"
    shutil.copytree(tiny_set, root, ignore=shutil.ignore_patterns("_gt"))
    (root / "audio/000001.wav").write_bytes(b"RIFF\x00\x00garbage")
    (root / "view1/calib/000003.pickle").write_bytes(b"not a pickle")
    out = tmp_path / "s.csv"
    assert _estimate(root, out, audio_model) == 0
    err = capsys.readouterr().err
    assert "000003" in err and "000003.pickle" in err
    rows, ref = read_submission(out), read_submission(clean_run)
    assert sorted(rows, key=int) == [str(i) for i in range(N)]
    assert all(v == -1 for c, v in rows["3"].items() if c != "Configuration ID")  # unreadable: all -1
    for c in ("None", "Pasta", "Rice", "Water", "Filling type", "Empty", "Half-full", "Full", "Filling level"):
        assert rows["1"][c] == -1, c  # its sound is broken: no type, level, not recording 0's
    assert "000001.wav" in _report(out)["recordings"]["000001"]["tasks"]["audio"]["reason"]
    for i in ("0", "2", "4", "5"):
        assert {c: v for c, v in rows[i].items() if c != "Execution time"} == \
            {c: v for c, v in ref[i].items() if c != "Execution time"}


# A `fillmass estimate` that stops at a named point and waits there to be killed: the point's
# n-th call writes the marker file (the child's pid) and sleeps. Where a file is being written
# (a cache entry, the CSV), half of it is in its temporary file when the child stops.
_PAUSING_CHILD = r"""
import os, sys, time
from pathlib import Path
import fusion.pipeline as p, fusion.scores as sc

point, n, marker = os.environ["PAUSE_POINT"], int(os.environ["PAUSE_N"]), Path(os.environ["PAUSE_MARKER"])
calls = [0]

def reached():
    calls[0] += 1
    return calls[0] == n

def pause():
    marker.write_text(str(os.getpid()))
    time.sleep(600)

def before(owner, name):
    f = getattr(owner, name)
    def g(*a, **k):
        if reached():
            pause()
        return f(*a, **k)
    setattr(owner, name, g)

def after(owner, name):
    f = getattr(owner, name)
    def g(*a, **k):
        r = f(*a, **k)
        if reached():
            pause()
        return r
    setattr(owner, name, g)

def half_written(module):
    f = module.write_atomic
    def g(path, write):
        def w(tmp):
            write(tmp)
            if reached():
                data = tmp.read_bytes()
                tmp.write_bytes(data[: len(data) // 2])
                pause()
        return f(path, w)
    module.write_atomic = g

if point == "recording":  # in the middle of a recording: its capacity done, its sound next
    before(p, "_audio")
elif point == "cache-write":
    half_written(p)
elif point == "between":  # an entry renamed into place, the next recording not started
    after(p.ResultCache, "put")
elif point == "csv":
    half_written(sc)
elif point == "random":  # kill -9 from a timer, n ms after the first recording starts
    import signal, threading
    f = p.process_recording
    def g(*a, **k):
        if not calls[0]:
            calls[0] = 1
            threading.Timer(n / 1000, os.kill, (os.getpid(), signal.SIGKILL)).start()
        return f(*a, **k)
    p.process_recording = g
    def gate(*a, **k):  # the timer strikes before the run could complete
        time.sleep(600)
    p.write_submission = gate
from fusion.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _pausing_run(cmd_args: list[str], point: str, n: int, marker: Path) -> subprocess.Popen:
    env = {**os.environ, "PAUSE_POINT": point, "PAUSE_N": str(n), "PAUSE_MARKER": str(marker)}
    marker.unlink(missing_ok=True)
    return subprocess.Popen([sys.executable, "-c", _PAUSING_CHILD, *cmd_args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(marker: Path, proc: subprocess.Popen, what: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before {what}: {proc.stderr.read().decode()[-2000:]}")
        assert time.monotonic() < deadline, f"{what} not reached in {timeout} s"
        time.sleep(0.01)


def _entries(cache: Path) -> list[str]:
    return sorted(p.stem for p in cache.glob("*.json"))


def test_sigkill_at_every_stage_then_rerun_finishes_only_the_rest(tiny_set, audio_model, clean_run, tmp_path,
                                                                 capsys):
    """kill -9 in the middle of a recording (while a second run on the same output is refused),
    half-way through a cache entry's write, between two recordings, at a random moment (0-2 s
    after the run's first recording starts) and half-way through the CSV's write. After each kill every entry visible is whole and the CSV absent,
    and the next run is not blocked by the dead one's lock; the last run computes nothing more
    and gives the clean run's CSV. Which recording each point strikes, and the moment, are
    drawn at random (FILLMASS_TEST_KILL_SEED replays a draw)."""
    import random

    seed = int(os.environ.get("FILLMASS_TEST_KILL_SEED", random.randrange(1 << 30)))
    rng = random.Random(seed)
    out, cache, marker = tmp_path / "s.csv", tmp_path / "s.csv.cache", tmp_path / "paused"
    args = ["estimate", str(tiny_set), "--out", str(out), "--audio-model", str(audio_model), "--no-progress"]
    plan = [("recording", rng.randint(1, 3)), ("cache-write", 1), ("between", 1), ("random", rng.randint(0, 2000)),
            ("csv", 1)]
    done: list[str] = []
    for point, n in plan:
        why = f"kill {point} ({n}), seed {seed}"
        if point == "random":  # the child kills itself n ms after its first recording starts
            proc = _pausing_run(args, point, n, marker)
            assert proc.wait(timeout=180) == -signal.SIGKILL, why
        else:
            proc = _pausing_run(args, point, n, marker)
            _wait_for(marker, proc, why)
        if point == "recording":  # meanwhile, a second run on the same output is refused
            assert main(args) == 2, why
            err = capsys.readouterr().err
            assert "another `fillmass estimate`" in err and f"pid {proc.pid}" in err, err
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        now = _entries(cache)
        assert set(done) <= set(now), why
        for rid in now:  # every entry visible is whole
            json.loads((cache / f"{rid}.json").read_text())
        expected = {"recording": n - 1, "cache-write": 0, "between": 1}.get(point)
        if expected is not None:
            assert len(now) - len(done) == expected, f"{why}: {len(done)} -> {len(now)} entries"
        if point == "cache-write":
            assert list(cache.glob(".*.tmp")), why  # the half-written entry, in its temporary file
        if point == "csv":
            assert len(now) == N and list(tmp_path.glob(".s.csv.*.tmp")), why
        assert not out.exists(), why  # the CSV is written once, whole, at the end
        done = now
    assert _estimate(tiny_set, out, audio_model) == 0
    rep = _report(out)
    assert sorted(rep["cached"]) == done and rep["corrupt"] == [], seed
    assert rep["computed"] == [], seed  # the CSV kill came after the last recording
    assert _rows_without_time(out) == _rows_without_time(clean_run), seed
    assert not list(cache.glob(".*.tmp")) and not list(tmp_path.glob(".s.csv.*.tmp"))


def test_two_local_dask_workers_give_the_serial_csv(tiny_set, audio_model, clean_run, tmp_path):
    out = tmp_path / "s.csv"
    assert _estimate(tiny_set, out, audio_model, "--workers", "2") == 0
    assert len(_report(out)["computed"]) == N
    assert _rows_without_time(out) == _rows_without_time(clean_run)


def test_workers_killed_at_several_points_are_replaced_and_each_run_completes(tiny_set, audio_model, clean_run,
                                                                              tmp_path):
    """An existing cluster (--scheduler, 127.0.0.1) of two workers. Two runs; in each the test
    kill -9s worker processes while they run recordings: one as the first recordings start,
    then both at once when k results are in (k drawn at random). The nannies restart them, the
    scheduler reschedules their recordings, and each run's CSV is the clean one's."""
    import random
    import threading

    from distributed import Client, LocalCluster

    from fusion.pipeline import PipelineConfig, run_pipeline

    seed = int(os.environ.get("FILLMASS_TEST_KILL_SEED", random.randrange(1 << 30)))
    rng = random.Random(seed)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        for i, (when, victims) in enumerate(((0, 1), (rng.randint(1, N - 3), 2))):
            why = f"run {i}: kill {victims} worker(s) after {when} results, seed {seed}"
            out = tmp_path / f"s{i}.csv"
            box = {}
            t = threading.Thread(target=lambda: box.setdefault("rep", run_pipeline(
                tiny_set, out, PipelineConfig(audio_model=audio_model), scheduler=cluster.scheduler_address,
                progress=False, log=lambda s: None)))
            t.start()
            killed = []
            deadline = time.monotonic() + 120
            while not killed and time.monotonic() < deadline and t.is_alive():
                if len(_entries(out.with_name(out.name + ".cache"))) >= when:
                    busy = [a for a, keys in client.processing().items()
                            if any(str(k).startswith("fillmass-") for k in keys)]
                    if len(busy) >= victims:
                        for pid in client.run(os.getpid, workers=busy[:victims]).values():
                            os.kill(pid, signal.SIGKILL)
                        killed = busy[:victims]
                time.sleep(0.01)
            t.join(timeout=300)
            assert killed, f"{why}: no recording was seen running"
            rep = box["rep"]
            assert not rep.bad and len(rep.computed) == N, (why, rep.bad)
            assert _rows_without_time(out) == _rows_without_time(clean_run), why
            client.wait_for_workers(2, timeout=120)


def test_cache_entries_that_are_not_files_are_reported_and_replaced(clean_run, tiny_set, audio_model, tmp_path,
                                                                     capsys):
    """An entry that is a folder, a dangling link or empty: reported as corrupt, recomputed and
    written over; the CSV is the clean one's."""
    out, cache = tmp_path / "s.csv", tmp_path / "s.csv.cache"
    shutil.copytree(clean_run.with_name(clean_run.name + ".cache"), cache)
    (cache / "000001.json").unlink()
    (cache / "000001.json").mkdir()
    (cache / "000001.json" / "x").write_text("inside")
    (cache / "000003.json").unlink()
    (cache / "000003.json").symlink_to(tmp_path / "nowhere")
    (cache / "000005.json").write_text("")
    assert _estimate(tiny_set, out, audio_model) == 0
    err = capsys.readouterr().err
    assert "000001.json: not a regular file" in err and "000005.json: unreadable" in err, err
    rep = _report(out)  # (an edit of the estimators' code meanwhile would recompute the others too)
    assert sorted(rep["corrupt"]) == ["000001", "000003", "000005"] and set(rep["corrupt"]) <= set(rep["computed"])
    assert _rows_without_time(out) == _rows_without_time(clean_run)
    assert all((cache / f"{i:06d}.json").is_file() and not (cache / f"{i:06d}.json").is_symlink() for i in range(N))


def test_estimate_refuses_a_bad_scheduler_address_and_root(tiny_set, audio_model, tmp_path, capsys):
    assert _estimate(tiny_set, tmp_path / "s.csv", audio_model, "--scheduler", "127.0.0.1:8786") == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err
    assert _estimate(tmp_path / "missing", tmp_path / "s.csv", audio_model) == 2
    assert "missing" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("")
    assert _estimate(tiny_set, tmp_path / "a_file" / "s.csv", audio_model) == 2  # unwritable output
    assert "cannot write" in capsys.readouterr().err


def test_mass_of_a_recording_follows_its_capacity_and_audio():
    """The row's mass is capacity x fraction x density of the decided (or expected) classes,
    in grams, from a capacity in m^3."""
    from fusion.pipeline import _row
    from fusion.mass import filling_mass

    audio = {"type_proba": [0.0, 0.1, 0.2, 0.7], "level_proba": [0.0, 0.3, 0.7], "filling_type": 3,
             "filling_level": 2}
    cap = {"capacity": 5e-4, "width_top": 0.08, "width_bottom": -1.0, "height": 0.12}
    row = _row("000007", cap, audio, filling_mass(5e-4, 2, 3))
    assert row["Configuration ID"] == 7 and row["Container capacity"] == pytest.approx(500.0)
    assert row["Filling mass"] == pytest.approx(450.0) and row["Water"] == 0.7 and row["Full"] == 0.7
    assert row["Width at the top"] == pytest.approx(80.0) and row["Width at the bottom"] == -1
    assert np.isclose(row["Height"], 120.0)


def test_demo_runs_the_whole_pipeline_and_names_its_folder(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "recording 000002 (container 102)" in text and "capacity auto" in text and "(annotated 865 mL)" in text
    assert "s8" in text and f"fillmass view" in text and str(out) in text
    assert read_submission(out / "submission.csv").keys() == {"0", "1", "2"}
    assert (out / "report.md").is_file() and (out / "scores.json").is_file()


def test_the_capacity_decodes_and_keys_only_the_posed_views_rgb_and_depth(tiny_set, audio_model, clean_run,
                                                                            tmp_path):
    """ir1, ir2 and the worn view c4 (no extrinsics) are neither decoded nor hashed: broken or
    missing, they change neither a recording's result nor its cache key; a posed view's rgb
    does change the key."""
    from fusion.ccm import open_recording
    from fusion.pipeline import PipelineConfig, cache_key, model_digest, process_recording

    rid = "000001"
    root = tmp_path / "set"
    shutil.copytree(tiny_set, root, ignore=shutil.ignore_patterns("_gt"))
    config = PipelineConfig(audio_model=audio_model)
    models = model_digest(audio_model) + "+" + model_digest(None)

    def key(r):
        return cache_key(open_recording(r, rid), config, r, models=models)

    k0 = key(root)
    broken = [*root.glob(f"view*/infrared*/{rid}.mp4"), root / f"view4/rgb/{rid}.mp4"]
    assert len(broken) == 9
    for p in broken[:-1]:
        p.write_bytes(b"not a video")
    shutil.rmtree(root / f"view4/depth/{rid}")
    assert key(root) == k0
    res = process_recording(root, rid, config)
    ref = _report(clean_run)["recordings"][rid]
    assert res.error is None and res.tasks["capacity"]["status"] == ref["tasks"]["capacity"]["status"] == "ok"

    def timeless(d):
        return {k: v for k, v in d.items() if k not in ("Execution time", "seconds")}

    assert timeless(res.row) == timeless(ref["row"])
    assert {k: timeless(v) for k, v in res.capacity.items()} == {k: timeless(v) for k, v in ref["capacity"].items()}
    # c4's rgb frame count bounds the frames used, so its video is in the key by its header
    c4_video = broken[-1].read_bytes()
    broken[-1].write_bytes(b"not a video")
    assert key(root) != k0
    broken[-1].write_bytes(c4_video)
    assert key(root) == k0
    rgb = root / f"view1/rgb/{rid}.mp4"
    rgb.write_bytes(rgb.read_bytes()[:-1] + b"\0")
    assert key(root) != k0


def test_frame_spread_picks_frames_inside_the_shortest_view():
    from fusion.pipeline import PipelineConfig, recording_frames

    class Rec:  # the part of a Recording that recording_frames reads
        views = ("c1", "c2", "c4")
        counts = {"c1": 300, "c2": 240, "c4": 241}

        def streams(self, v):
            return ("rgb", "depth")

        def frame_count(self, v, stream):
            return self.counts[v]

    assert recording_frames(Rec(), PipelineConfig()) == (0, 1, 2)
    assert recording_frames(Rec(), PipelineConfig(frames=(5,), frame_spread=3)) == (60, 120, 180)
    assert recording_frames(Rec(), PipelineConfig(frame_spread=1)) == (120,)
    Rec.counts = {"c1": 3, "c2": 3, "c4": 3}
    assert recording_frames(Rec(), PipelineConfig(frame_spread=3)) == (0, 1, 2)  # a 3-frame set: all
    assert recording_frames(Rec(), PipelineConfig(frame_spread=5)) == (0, 1, 2)
