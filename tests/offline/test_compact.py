"""``offline compact``: header and episode records only, read by ``offline`` as the originals.

On real logs of every writer: the toy demo's, a resumed one, the virtual King Spider's
(``onboard run``) and the humanoid's (``sim run``). The checks compare what ``load_runs`` and
``offline curves`` make of the compact copies with what they make of the sources.
"""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from offline.cli import main
from offline.compact import KEPT_RECORDS, compact_logs
from offline.logs import load_runs
from onboard.formats import LogWriter, file_digest, pack, read_log

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("offline_compact_fixtures", Path(__file__).with_name("fixtures.py"))
fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fixtures
_spec.loader.exec_module(fixtures)
toy_logs = fixtures.toy_logs


def _same_reading(sources: list[Path], compacted: list[Path]) -> None:
    """load_runs sees the same runs and episodes; only the action table and counts differ."""
    original, compact = load_runs(sources, actions=False), load_runs(compacted)
    pd.testing.assert_frame_equal(original.episodes, compact.episodes)
    columns = [c for c in original.runs.columns if c not in ("path", "actions")]
    pd.testing.assert_frame_equal(original.runs[columns], compact.runs[columns])
    assert compact.actions.empty and (compact.runs["actions"] == 0).all()
    assert pack(original.headers) == pack(compact.headers)


def test_compact_toy_logs_keep_header_and_episodes_and_give_the_same_curves(toy_logs, tmp_path, capsys):
    out = tmp_path / "compact"
    assert main(["compact", str(toy_logs.directory), "--out", str(out)]) == 0
    compacted = sorted(out.glob("*.msgpack"))
    assert [p.name for p in compacted] == [p.name for p in toy_logs.paths]
    for source, target in zip(toy_logs.paths, compacted):
        before, after = read_log(source), read_log(target)
        assert after.complete and pack(after.header) == pack(before.header)  # bit for bit, arrays too
        kept = [r for r in before.records if r["type"] in KEPT_RECORDS]
        assert pack(after.records[:-1]) == pack(kept) and len(kept) == toy_logs.episodes
        note = after.records[-1]
        assert note["type"] == "compacted" and note["source_sha256"] == file_digest(source)
        assert note["dropped"] == {"action": sum(r["type"] == "action" for r in before.records), "checkpoint": 1}
        assert target.stat().st_size < source.stat().st_size / 3
    _same_reading(toy_logs.paths, compacted)
    for folder, logs in (("original", toy_logs.directory), ("compact", out)):
        assert main(["curves", str(logs), "--out", str(tmp_path / folder), "--last", "8"]) == 0
    summaries = [(tmp_path / f / "summary.csv").read_text() for f in ("original", "compact")]
    assert summaries[0] == summaries[1] and "dcob" in summaries[0]
    assert "6 logs compacted" in capsys.readouterr().out


def test_a_resumed_log_keeps_its_resume_marker_so_a_redone_episode_counts_once(toy_logs, tmp_path):
    """Cut a real log mid-record, resume it and write the rest of the source's records again:
    the episode that was cut off is re-done after the resume, as a resumed run does."""
    source = toy_logs.paths[0]
    records = read_log(source).records
    cut_at = next(i for i, r in enumerate(records) if r["type"] == "episode" and r["index"] == 10) + 3
    resumed = fixtures.truncate_copy(source, tmp_path / "logs" / source.name, records=cut_at)
    redo_from = next(i for i, r in enumerate(records) if r["type"] == "episode" and r["index"] == 9) + 1
    with LogWriter(resumed, resume=True) as log:
        for record in records[redo_from:]:
            log.write(record["type"], **{k: v for k, v in record.items() if k != "type"})
    [result] = compact_logs([resumed], tmp_path / "compact")
    kinds = [r["type"] for r in read_log(result.target).records]
    assert kinds.count("resume") == 1 and kinds.count("episode") == toy_logs.episodes + 1  # episode 10 twice
    _same_reading([resumed], [result.target])
    assert list(load_runs(result.target).episodes["episode"]) == list(range(toy_logs.episodes))


def test_compacting_again_replaces_the_compact_copy(toy_logs, tmp_path):
    out = tmp_path / "compact"
    first = compact_logs(toy_logs.paths[:1], out)[0].target.read_bytes()
    assert compact_logs(toy_logs.paths[:1], out)[0].target.read_bytes() == first
    assert sorted(p.name for p in out.iterdir()) == [toy_logs.paths[0].name]  # no temp file left


@pytest.mark.parametrize("case", ["into-own-folder", "same-name-twice", "missing", "not-a-log"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(toy_logs, tmp_path, capsys, case):
    source = toy_logs.paths[0]
    if case == "into-own-folder":
        args, needle = [str(source), "--out", str(toy_logs.directory)], "would be overwritten"
    elif case == "same-name-twice":
        other = tmp_path / "elsewhere" / source.name
        other.parent.mkdir()
        other.write_bytes(source.read_bytes())
        args, needle = [str(source), str(other), "--out", str(tmp_path / "out")], "have the same name"
    elif case == "missing":
        args, needle = [str(tmp_path / "nope.msgpack"), "--out", str(tmp_path / "out")], "no such file"
    else:
        args, needle = [str(fixtures.write_non_log(tmp_path / "bf.msgpack", "bfset")), "--out",
                        str(tmp_path / "out")], "not a 'dcob-log' header"
    before = source.read_bytes()
    assert main(["compact", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("offline: ") and len(err.splitlines()) == 1 and needle in err, err
    assert source.read_bytes() == before and not (tmp_path / "out").exists()


def test_compact_logs_of_the_virtual_king_spider_and_the_humanoid(tmp_path):
    pytest.importorskip("pybullet")
    from sim.experiment import RunConfig
    from sim.humanoid.runner import execute

    logs = tmp_path / "logs"
    humanoid = execute(RunConfig("5dof-grid", "crawl", "dcob", seed=1, episodes=3, max_episode_seconds=1.0,
                                 action_records="all", checkpoint_every=2), logs)
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "run", "--auto-start", "--episodes", "2",
                           "--max-episode-seconds", "2", "--log-dir", str(logs)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    sources = sorted(logs.glob("*.msgpack"))
    assert len(sources) == 2 and Path(humanoid.path) in sources
    results = compact_logs(sources, tmp_path / "compact")
    for r in results:
        assert r.dropped["checkpoint"] >= 1 and r.dropped["action"] >= 2 and r.target_bytes < r.source_bytes / 10
    _same_reading(sources, [r.target for r in results])
    onboard_log = next(r.target for r in results if r.target.name.startswith("king-spider"))
    episodes = [rec for rec in read_log(onboard_log).records if rec["type"] == "episode"]
    assert [e["index"] for e in episodes] == [0, 1] and all("ir_start" in e for e in episodes)


def test_a_large_bf_set_is_written_once_beside_the_compact_logs(tmp_path, capsys):
    """5-DoF-Dyn's BF set (215 units, full 21 × 21 covariances) is 0.8 MB: the compact logs of a
    condition share one BF-set file, and read as their sources do (headers included)."""
    pytest.importorskip("pybullet")
    from offline.compact import SHARED_BFSET_BYTES, with_bfset
    from onboard.bfset import BFSet
    from sim.experiment import RunConfig
    from sim.humanoid.runner import execute

    logs = tmp_path / "logs"
    runs = [execute(RunConfig("5dof-dyn", "crawl", method, seed=seed, episodes=2, max_episode_seconds=0.5), logs)
            for method, seed in (("dcob", 0), ("grid3", 1))]
    sources = sorted(Path(r.path) for r in runs)
    out = tmp_path / "compact"
    results = compact_logs(sources, out)
    shared = sorted(out.glob("*.bfset"))
    assert len(shared) == 1 and shared[0].stat().st_size > SHARED_BFSET_BYTES
    bfset = BFSet.load(shared[0])
    for r in results:
        header = read_log(r.target).header
        assert header["bfset"] == {"file": shared[0].name, "digest": bfset.digest} == {
            "file": shared[0].name, "digest": header["bfset_digest"]}
        assert r.target_bytes < 20_000 and r.shared_bfset == shared[0]  # the episodes and a header: no BF set
        assert pack(with_bfset(header, r.target)) == pack(read_log(r.source).header)
    _same_reading(sources, [r.target for r in results])
    assert main(["curves", str(out), "--out", str(tmp_path / "curves")]) == 0
    assert main(["compact", str(logs), "--out", str(out)]) == 0
    assert f"{shared[0]}: the BF set their headers refer to, written once" in capsys.readouterr().out
    assert compact_logs(sources, out) and sorted(out.glob("*.bfset")) == shared  # again: the same one file

    shared[0].rename(tmp_path / "elsewhere.bfset")  # the curves do not need it: a warning, not a failure
    with pytest.warns(UserWarning, match="cannot be read.*keep the .bfset file beside"):
        assert len(load_runs(out).runs) == 2
    with pytest.raises(ValueError, match="holds another BF set"):
        other = BFSet.load(tmp_path / "elsewhere.bfset")
        other = BFSet(other.centers + 0.1, other.cov_kind, other.cov, other.state_indices, other.names,
                      other.state_dim, other.box_low, other.box_high)
        other.save(shared[0])
        with_bfset(read_log(results[0].target).header, results[0].target)
