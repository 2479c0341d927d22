"""The README and the documentation site say what is true: the README's commands are the ones CI runs,
the generated scenario reference has a row for every schema field (and says so when one is missing),
and every benchmark result names the code version and machine it was measured on.

The site itself is built by .ci/run (``mkdocs build --strict``); these checks need no MkDocs."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI = ROOT / ".ci" / "run"

INSTALL_AND_RUN = "python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/dmpc run"
INSTALL_AND_TEST = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/pytest"


def _generator(name: str = "generate"):
    spec = importlib.util.spec_from_file_location(f"docs_{name}", ROOT / "docs" / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_holds_the_two_commands_and_ci_runs_them():
    readme_lines = README.read_text().splitlines()
    assert INSTALL_AND_RUN in readme_lines and INSTALL_AND_TEST in readme_lines
    ci_lines = CI.read_text().splitlines()
    # .ci/run runs them as written, quiet (-q) and the first shortened with --days
    assert INSTALL_AND_RUN.replace("pip install .", "pip install -q .") + " --days 0.05" in ci_lines
    assert INSTALL_AND_TEST.replace("pip install -e", "pip install -q -e") in ci_lines
    # the getting-started page shows the README's own block, and the README's own table of what a run writes
    generate = _generator()
    assert INSTALL_AND_RUN in generate.render_readme_commands() and INSTALL_AND_TEST in generate.render_readme_commands()
    assert "| `kpis.json` |" in generate.render_run_files()


def test_readme_is_short_and_its_links_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if "://" not in target:
            assert (ROOT / target).exists(), f"README links to {target}, which does not exist"


def test_the_scenario_reference_has_every_field_of_the_schema():
    from pydantic import BaseModel

    from dmpc.scenarios import schema

    generate = _generator()
    reference = generate.render_scenario_reference()  # raises when a field is left out
    assert generate.missing_fields(reference) == []
    in_files = set(schema.Scenario.model_json_schema()["$defs"])
    models = [m for m in vars(schema).values() if isinstance(m, type) and issubclass(m, BaseModel) and m.__name__ in in_files]
    assert len(models) == len(in_files) > 10
    for model in models:
        assert f"{{ #model-{model.__name__.lower()} }}" in reference
    # the check fails when a row is missing: drop the row of the ADMM penalty and it is named
    without = "\n".join(line for line in reference.splitlines() if not line.startswith("| `rho` |"))
    assert "Admm.rho" in generate.missing_fields(without)
    assert schema.Admm.model_fields["rho"].description in reference


def test_benchmark_results_are_stamped_and_name_their_script():
    results = sorted((ROOT / "benchmarks" / "results").glob("*.json"))
    assert results, "no benchmark results"
    for path in results:
        document = json.loads(path.read_text())
        assert (ROOT / "benchmarks" / f"{document['benchmark']}.py").exists(), f"{path.name}: no script {document['benchmark']}.py"
        assert path.name.split(".")[0] == document["benchmark"]
        assert re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?|v?[\w.]+-\d+-g[0-9a-f]+(-dirty)?", document["code_version"]), path.name
        assert document["date"] and document["machine"]["cores"] and "results" in document


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if p.name != "provenance.py"))
def test_every_benchmark_has_a_smoke_mode_and_writes_stamped_results(script):
    text = (ROOT / "benchmarks" / script).read_text()
    assert '"--smoke"' in text
    # its results go to benchmarks/results/<its own name>.json
    assert re.search(rf'write_results\(\s*"{Path(script).stem}"', text)


def test_the_module_list_covers_every_module_of_the_installed_package():
    import importlib
    import pkgutil

    listed = {name for name, _, _ in _generator().modules()}
    installed = set()
    for package in ("dmpc", "dmpc.agents", "dmpc.coordinator", "dmpc.plant", "dmpc.messages", "dmpc.scenarios"):
        for info in pkgutil.walk_packages(importlib.import_module(package).__path__, prefix=package + "."):
            installed.add(info.name)
    assert {"dmpc.agents.ocp", "dmpc.coordinator.engine", "dmpc.model.physics", "dmpc.records.record"} <= installed
    assert installed <= listed, f"the architecture page's module list leaves out {sorted(installed - listed)}"


def test_rst_docstrings_become_markdown():
    convert = _generator("rst_docstrings").rst_to_markdown
    text = """Every key comes from :class:`~.keys.BusKeys` and ``ANY``. The layout::

    zone/<id>/cca    ZoneCca

==========  =====
role        lists
==========  =====
zone        subscribes
==========  =====

After."""
    out = convert(text)
    assert "Every key comes from `BusKeys` and `ANY`. The layout:" in out
    assert "```text\nzone/<id>/cca    ZoneCca\n```" in out
    table = out.split("```text")[2]
    assert table.count("==========  =====") == 3 and "zone        subscribes" in table
    assert out.rstrip().endswith("After.")


def test_the_cli_reference_has_every_command():
    import argparse

    from dmpc.cli import build_parser

    reference = _generator().render_cli_reference()
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert {"run", "compare", "zone", "check"} <= set(commands)
    for name in commands:
        assert f"## `dmpc {name}`" in reference


def test_the_energyplus_table_shows_each_case_against_the_native_control(tmp_path):
    def figures(hvac, steps, by_zone, versus):
        per_zone = sum(by_zone.values()) / len(by_zone)
        return {"steps": steps, "hvac_kWh": hvac, "hvac_vs_native": versus, "discomfort_Kh_by_zone": by_zone, "discomfort_Kh_per_zone": per_zone}

    rows = {
        "native": {"days": 7.0, "whole_run": figures(380.0, 672, {"a": 1.0, "b": 3.0}, 0.0), "common_period": figures(100.0, 192, {"a": 0.5, "b": 0.5}, 0.0)},
        "centralized": {"days": 2.0, "whole_run": figures(90.0, 192, {"a": 0.2, "b": 0.4}, None)},
    }
    rows["centralized"]["common_period"] = figures(90.0, 192, {"a": 0.2, "b": 0.4}, -0.1)
    for row in rows.values():
        row.update(computation_s=1234.0, solver_failures=0)
    document = {
        "code_version": "abc1234",
        "date": "2026-12-22T08:00:00",
        "results": {"rows": rows, "common_steps": 192, "hvac_meters": ["Electricity:HVAC", "NaturalGas:HVAC"]},
    }
    path = tmp_path / "energyplus_week.json"
    path.write_text(json.dumps(document))
    table = _generator().render_energyplus_table(path)
    assert "Electricity:HVAC + NaturalGas:HVAC" in table and "first 2 days" in table
    assert "| the IDF's own control | 7 | 380.0 | +0.0 % | 2.00 | b 3.00 | 100.0 | +0.0 % | 0.50 | 1,234 | 0 |" in table
    assert "| centralized MPC | 2 | 90.0 | - | 0.30 | b 0.40 | 90.0 | -10.0 % | 0.30 | 1,234 | 0 |" in table
    # runs of one length: no common-period columns, which would repeat the whole run's
    del rows["centralized"]
    document["results"]["common_steps"] = 672
    path.write_text(json.dumps(document))
    table = _generator().render_energyplus_table(path)
    assert "first" not in table and "| the IDF's own control | 7 | 380.0 | +0.0 % | 2.00 | b 3.00 | 1,234 | 0 |" in table


def test_the_offset_free_table_shows_each_run_of_the_result_file(tmp_path):
    kpis = {"energy_kJ": 231192.0, "discomfort_Kh": 0.39, "closed_loop_cost": 71.3, "solver_failures": 0}
    rows = {
        "stated_mismatch": {
            "baseline": {"rule-based": {"energy_kJ": 255380.0, "discomfort_Kh": 0.0, "closed_loop_cost": 70.9, "solver_failures": 0}},
            "offset_free": {"distributed": kpis, "centralized": {**kpis, "solver_failures": 2}},
        }
    }
    document = {"code_version": "abc1234", "date": "2026-12-22T04:00:00", "results": {"days": 5.0, "rows": rows, "runs_done": 3, "runs_planned": 4}}
    path = tmp_path / "offset_free.json"
    path.write_text(json.dumps(document))
    table = _generator().render_offset_free_table(path)
    assert "(3 of 4 runs)" in table
    assert "| the stated mismatch | offset-free | 231.2 MJ, 0.39 K h, 71.3 | 231.2 MJ, 0.39 K h, 71.3, 2 failures |" in table
    assert "| the stated mismatch | rule-based baseline | 255.4 MJ, 0 K h, 70.9 | (the same) |" in table


def test_the_fault_table_shows_each_fault_test_with_its_figures_and_its_result(tmp_path):
    rows = [
        {
            "test": "tests/test_faults.py::test_a_killed_plant_restarts_from_its_last_published_state",
            "fault": "plant SIGKILLed, restarted",
            "detected_after_s": 0.0412,
            "outcome": "recovered",
            "steps_lost": 0,
            "note": "the new plant continued at step 4",
            "result": "passed",
            "duration_s": 61.2,
        },
        {
            "test": "tests/test_full_disk.py::test_a_run_directory_that_fills_up",
            "fault": None,
            "detected_after_s": None,
            "outcome": None,
            "steps_lost": None,
            "note": "AssertionError: the run went | on",
            "result": "failed",
            "duration_s": 90.0,
        },
    ]
    command = "python benchmarks/faults.py --no-long"
    document = {"code_version": "abc1234", "date": "2026-12-22T05:00:00", "command": command, "results": {"long_tests": False, "rows": rows}}
    path = tmp_path / "faults.json"
    path.write_text(json.dumps(document))
    table = _generator().render_fault_table(path)
    assert f"Code `abc1234`, measured 2026-12-22; command `{command}` (without the tests marked long); 2 fault tests, **1 failed**." in table
    plant = "`test_a_killed_plant_restarts_from_its_last_published_state`: passed"
    assert f"| plant SIGKILLed, restarted | 0.04 s | recovered | 0 | the new plant continued at step 4 | {plant} |" in table
    assert "| test_a_run_directory_that_fills_up | - | - | - | AssertionError: the run went \\| on | `test_a_run_directory_that_fills_up`: failed |" in table
    assert "No `benchmarks/results/faults.json` yet" in _generator().render_fault_table(tmp_path / "absent.json")
