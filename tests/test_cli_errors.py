"""User errors: one line naming the problem, exit status 2, no traceback."""

import socket

import pytest

from dmpc.cli import main


def test_an_endpoint_in_use_is_a_user_error(capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["router", "--listen", f"tcp/127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "Address already in use" in err and "Traceback" not in err and ".rs:" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_misspelt_zenoh_config_key_is_a_user_error(tmp_path, capsys):
    config = tmp_path / "bad.json5"
    config.write_text('{ mode: "peer", scoutin: { multicast: { enabled: false } } }')
    assert main(["router", "--config", str(config)]) == 2
    assert "zenoh configuration" in capsys.readouterr().err


def test_join_needs_a_run_directory(tmp_path, capsys):
    assert main(["zone", "--join", str(tmp_path), "--zone", "room1"]) == 2
    assert "bus.json" in capsys.readouterr().err


def test_resume_needs_a_run_record_and_takes_nothing_the_record_says(tmp_path, capsys):
    assert main(["coordinator", "--resume", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "cannot read the run record" in err and "Traceback" not in err
    assert main(["coordinator", "six_rooms", "--resume", str(tmp_path)]) == 2
    assert "give none of them" in capsys.readouterr().err


@pytest.mark.long
def test_compare_runs_the_chosen_strategies_only_in_the_order_given(tmp_path, capsys):
    """Also side by side (--jobs 2: each strategy in its own process, started slowest first): the
    table keeps the order asked for, and a run's figures are those it has when run alone."""
    import json

    from dmpc import api

    out = tmp_path / "cmp"
    days = 900 / 86400
    assert main(["compare", "--days", str(days), "--strategies", "distributed,rule-based", "--out", str(out), "--no-plots", "--jobs", "2"]) == 0
    table = (out / "comparison.md").read_text()
    rows = [line.split("|")[1].strip() for line in table.split("The paper's")[0].splitlines() if line.startswith("| ") and "strategy" not in line]
    assert rows == ["distributed", "rule-based"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["distributed", "rule-based"]
    alone = api.run("six_rooms", "rule-based", days).kpis
    side_by_side = json.loads((out / "comparison.json").read_text())["ours"]["rule-based"]
    for key in ("energy_kJ", "discomfort_Kh", "closed_loop_cost", "energy_kJ_by_source"):
        assert side_by_side[key] == alone[key], key


def test_compare_refuses_an_unknown_or_repeated_strategy(capsys):
    import pytest

    for bad in ("distributed,fuzzy", "rule-based,rule-based", ","):
        with pytest.raises(SystemExit) as exited:
            main(["compare", "--strategies", bad])
        assert exited.value.code == 2
        err = capsys.readouterr().err
        assert "--strategies" in err and "rule-based, decentralized, centralized, distributed" in err and "Traceback" not in err


def test_a_failed_session_close_does_not_hide_the_error_that_ended_the_process(monkeypatch, capsys):
    """A zone that gave up ("no coordinator answered ...") and whose session close then timed out
    reports why it gave up, not "cannot open the Zenoh session"."""
    from zenoh import ZError

    from dmpc import cli

    def gives_up_then_close_fails(args):
        try:
            raise cli.UserError("no coordinator answered on dmpc/x/coordinator/register within 120 s")
        finally:
            raise ZError("close operation timed out!")

    monkeypatch.setattr(cli, "cmd_check", gives_up_then_close_fails)
    assert cli.main(["check", "six_rooms"]) == cli.EXIT_USER_ERROR
    err = capsys.readouterr().err
    assert "no coordinator answered on dmpc/x/coordinator/register within 120 s" in err
    assert "close operation timed out" in err and "cannot open" not in err
