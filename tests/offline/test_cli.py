"""offline alloc grid writes a BF file that onboard reads; offline info describes it."""
from __future__ import annotations

import io
import json
import re
import sys

import numpy as np
import pytest

from offline.cli import main
from onboard.bfset import BFSet


def test_alloc_grid_then_info(tmp_path, capsys):
    out = tmp_path / "ks.msgpack"
    assert main(["alloc", "grid", "--low=-1.7,-1.7,-1.7", "--high=1.7,1.7,1.7", "--counts", "3,3,3", "--state-dim",
                 "5", "--state-indices", "0,2,4", "--names", "a,b,c", "--sigma", "0.5,0.5,0.5", "-o", str(out)]) == 0
    bfset = BFSet.load(out)
    assert bfset.n_units == 27 and bfset.state_indices == (0, 2, 4) and bfset.names == ("a", "b", "c")
    assert np.allclose(bfset.cov, 0.25)
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_units"] == 27 and info["dim"] == 3 and info["state_dim"] == 5
    assert info["min_center_distance"] == 1.7
    assert info["d_n"] == pytest.approx({"min": 1.7, "mean": 1.7, "max": 1.7})
    assert info["provenance"]["method"] == "grid" and info["digest"] == bfset.digest


def test_info_on_a_truncated_file_is_a_one_line_error(tmp_path, capsys):
    good = tmp_path / "good.msgpack"
    main(["alloc", "grid", "--low=0", "--high=1", "--counts", "3", "--state-dim", "1", "--state-indices", "0",
          "-o", str(good)])
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(good.read_bytes()[:40])
    capsys.readouterr()
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and str(bad) in err and err.count("\n") == 1


def test_alloc_em_from_toy_motion_and_from_logs(tmp_path, capsys):
    out = tmp_path / "em.msgpack"
    assert main(["alloc", "em", "--toy-samples", "1500", "--units", "8", "--max-iter", "30", "-o", str(out)]) == 0
    assert "8 units at the start" in capsys.readouterr().out
    bfset = BFSet.load(out)
    assert bfset.cov_kind == "full" and 1 <= bfset.n_units <= 16 and bfset.provenance["method"] == "em"
    from onboard.cli import main as onboard_main

    assert onboard_main(["demo-toy", "--episodes", "5", "--log-dir", str(tmp_path / "logs"), "--quiet"]) == 0
    logs = [str(p) for p in (tmp_path / "logs").glob("*.msgpack")]
    out2 = tmp_path / "em-logs.msgpack"
    assert main(["alloc", "em", "--logs", *logs, "--units", "4", "--max-iter", "20", "--names", "p_x,p_y",
                 "-o", str(out2)]) == 0
    assert BFSet.load(out2).names == ("p_x", "p_y")


def test_alloc_em_needs_exactly_one_data_source(tmp_path, capsys):
    assert main(["alloc", "em", "-o", str(tmp_path / "x.msgpack")]) == 2
    assert "either --logs" in capsys.readouterr().err
    assert not (tmp_path / "x.msgpack").exists()


def test_bench_quick_json(capsys):
    assert main(["bench", "--quick", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sd, em = report["spring_damper"], report["em"]
    assert sd["speedup"] == pytest.approx(sd["reference_ms_per_step"] / sd["fast_ms_per_step"])
    assert em["fast_s_per_iter"] > 0 and em["reference_s_per_iter"] > 0


def test_bounds_that_start_negative_may_follow_a_space(tmp_path, capsys):
    spaced, joined = tmp_path / "spaced.msgpack", tmp_path / "joined.msgpack"
    common = ["--counts", "3,2", "--state-dim", "2", "--state-indices", "0,1"]
    assert main(["alloc", "grid", "--low", "-1.57,-0.5", "--high", "1,0.5", *common, "-o", str(spaced)]) == 0
    assert main(["alloc", "grid", "--low=-1.57,-0.5", "--high=1,0.5", *common, "-o", str(joined)]) == 0
    assert np.array_equal(BFSet.load(spaced).centers, BFSet.load(joined).centers)
    assert BFSet.load(spaced).centers[:, 0].min() == -1.57


@pytest.mark.parametrize("argv, message", [
    (["alloc", "grid", "--low=-1,a", "--high=1,1", "--counts", "3,3"], "argument --low: 'a' is not a finite number (in '-1,a')"),
    (["alloc", "grid", "--low=-1,-1", "--high=1,inf", "--counts", "3,3"], "argument --high: 'inf' is not a finite number"),
    (["alloc", "grid", "--low=-1,-1", "--high=1,1", "--counts", "3,0"], "argument --counts: '0' is below 1 (in '3,0')"),
    (["alloc", "spring-damper", "--low=0", "--high=1", "--state-indices", "0", "--state-dim", "1", "--n", "0"],
     "argument --n: must be at least 1, got 0"),
    (["alloc", "em", "--toy-samples", "ten"], "argument --toy-samples: 'ten' is not a whole number"),
    (["curves", "logs", "--out", "x", "--last", "-3"], "argument --last: must be at least 1, got -3"),
])
def test_bad_option_values_are_one_line_naming_the_option_and_item(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, *(["--state-dim", "2", "--state-indices", "0,1"] if argv[1:2] == ["grid"] else []),
              *(["-o", str(tmp_path / "x.msgpack")] if argv[0] == "alloc" else [])])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "x.msgpack").exists()


@pytest.mark.parametrize("argv", [[], ["alloc"], ["alloc", "em"], ["curves"], ["export"]])
def test_help_names_the_exit_codes(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert info.value.code == 0
    assert "exit codes: 0 done, 2 bad input" in text and "3 device or run fault, 130 stopped by Ctrl-C" in text
    if not argv:
        assert "EM" in text and "export" in text


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("quiet", [False, True])
def test_em_shows_its_iterations_on_a_terminal_only(tmp_path, monkeypatch, capsys, quiet):
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    argv = ["alloc", "em", "--toy-samples", "800", "--units", "6", "--max-iter", "12", "-o", str(tmp_path / "em.msgpack")]
    assert main(argv + (["--quiet"] if quiet else [])) == 0
    text = terminal.getvalue()
    if quiet:
        assert text == ""
        return
    counts = [int(n) for n in re.findall(r"\rEM: +\d+%\|[^|]*\| (\d+)/13 ", text)]
    assert counts and counts == sorted(counts) and "units, log-likelihood" in text
    iterations = BFSet.load(tmp_path / "em.msgpack").provenance["iterations"]
    assert counts[-1] in (iterations, iterations + 1)  # one E-step a pass; converged runs stop early
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal: no bar
    assert main(argv[:-1] + [str(tmp_path / "again.msgpack")]) == 0
    assert sys.stderr.getvalue() == ""
