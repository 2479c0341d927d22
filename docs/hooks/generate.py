"""MkDocs hook: the parts of the documentation that are generated from the code at build time.

A page asks for a generated part with a marker on a line of its own; the hook replaces it:

- ``<!-- generated: scenario-reference -->``: every table and field of the scenario schema
  (``dmpc.scenarios.schema.Scenario``'s JSON schema): type, default, constraints, description with
  its unit. The build fails if a field of a schema model is missing from it.
- ``<!-- generated: cli-reference -->``: every ``dmpc`` command's ``--help``, from ``dmpc.cli.build_parser``.
- ``<!-- generated: readme-commands -->``, ``<!-- generated: run-files -->``: the README's two commands
  and its table of what a run writes, so each is written once.
- ``<!-- generated: modules -->``: every module of the installed package with its docstring's
  first paragraph, read from the source (no import).
- ``<!-- generated: bus-roles -->``: what each process declares on the bus, from ``dmpc.messages.roles``.
- ``<!-- generated: kpi-keys -->``: the keys every kpis.json has, from tests/contracts.py.
- ``<!-- generated: benchmark-results -->``: every result file in benchmarks/results/, with the code
  version, machine and date it was measured on.
- ``<!-- generated: offset-free-table -->``: benchmarks/results/offset_free.json as the results page's table.
- ``<!-- generated: fault-table -->``: benchmarks/results/faults.json (benchmarks/faults.py) as the faults page's table.
- ``<!-- generated: energyplus-table -->``: benchmarks/results/energyplus_week.json as the results page's EnergyPlus table;
  ``energyplus-gains-table``: energyplus_week.gains.json, the run with the IDF's hourly gains, the same way.
- ``<!-- include: PATH -->``: a file of the checkout (its headings one level down).

The render functions import no MkDocs, so tests/test_docs_generated.py can check them without it.
"""

from __future__ import annotations

import ast
import json
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ROOT / "build" / "docs-packages"
RESULTS = ROOT / "benchmarks" / "results"
MARKER = re.compile(r"^<!-- (generated|include): ([\w./-]+) -->$", re.MULTILINE)


def package_dirs() -> dict[str, Path]:
    """Installed package name -> its directory in the checkout (pyproject's package-dir mapping)."""
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    return {package: ROOT / directory for package, directory in mapping.items()}


def stage_packages() -> Path:
    """The installed layout (``dmpc.agents`` is agents/, ...) as a tree of symlinks under build/, which
    mkdocstrings reads statically (the checkout's own layout has no dmpc/agents/)."""
    dirs = package_dirs()
    top = PACKAGES / "dmpc"
    top.mkdir(parents=True, exist_ok=True)
    for link in top.iterdir():
        if link.is_symlink():
            link.unlink()
    for entry in dirs["dmpc"].iterdir():
        if entry.name != "__pycache__":
            (top / entry.name).symlink_to(entry)
    for package, directory in dirs.items():
        if package.startswith("dmpc.") and package.count(".") == 1:
            (top / package.split(".", 1)[1]).symlink_to(directory)
    return PACKAGES


# --- the scenario reference -------------------------------------------------------------------


def _ref_name(schema: dict) -> str | None:
    ref = schema.get("$ref")
    return ref.rsplit("/", 1)[1] if ref else None


def _anchor(model: str) -> str:
    return "model-" + model.lower()


def _type_of(schema: dict) -> str:
    """A field's type in words, with a link to the table of a nested model."""
    if "$ref" in schema:
        name = _ref_name(schema)
        return f"[{name}](#{_anchor(name)})"
    if "anyOf" in schema:
        kinds = [_type_of(s) for s in schema["anyOf"]]
        return " or ".join(dict.fromkeys(kinds))
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    if "enum" in schema:
        return "one of " + ", ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    kind = schema.get("type")
    if kind == "array":
        items = schema.get("items")
        if isinstance(items, dict) and items:
            return f"list of {_type_of(items)}"
        if "prefixItems" in schema:
            return "list of (" + ", ".join(_type_of(s) for s in schema["prefixItems"]) + ")"
        return "list"
    if kind == "object":
        values = schema.get("additionalProperties")
        if isinstance(values, dict) and values:
            return f"table of name → {_type_of(values)}"
        return "table"
    names = {"string": "string", "number": "number", "integer": "integer", "boolean": "boolean", "null": "none"}
    if kind in names:
        text = names[kind]
        if schema.get("format"):
            text += f" ({schema['format']})"
        return text
    if isinstance(kind, list):
        return " or ".join(names.get(k, k) for k in kind)
    return "any"


_CONSTRAINTS = (
    ("exclusiveMinimum", "> {}"),
    ("minimum", "≥ {}"),
    ("exclusiveMaximum", "< {}"),
    ("maximum", "≤ {}"),
    ("minLength", "at least {} character{s}"),
    ("maxLength", "at most {} character{s}"),
    ("pattern", "matches `{}`"),
    ("minItems", "at least {} item{s}"),
    ("maxItems", "at most {} item{s}"),
)


def _constraints(schema: dict) -> list[str]:
    found = [text.format(schema[key], s="" if schema[key] == 1 else "s") for key, text in _CONSTRAINTS if key in schema]
    for option in schema.get("anyOf", []):
        found += [c for c in _constraints(option) if c not in found]
    items = schema.get("items")
    if isinstance(items, dict):
        found += [f"each {c}" for c in _constraints(items)]
    return found


def _default(schema: dict, required: bool) -> str:
    if required:
        return "required"
    if "default" not in schema:
        ref = _ref_name(schema)
        return "its table's defaults" if ref else "-"
    value = schema["default"]
    if value is None:
        return "none"
    if isinstance(value, dict | list) and len(json.dumps(value)) > 60:
        return "see its table" if _ref_name(schema) else f"`{json.dumps(value)[:57]}...`"
    return f"`{json.dumps(value)}`"


def _rst_inline(text: str) -> str:
    """The schema's descriptions and docstrings use reStructuredText roles and literals: as Markdown."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("docs_rst_docstrings", Path(__file__).with_name("rst_docstrings.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.rst_to_markdown(text)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _children(schema: dict) -> list[tuple[str, str]]:
    """(path suffix, model name) of the nested models a field holds."""
    if "$ref" in schema:
        return [("", _ref_name(schema))]
    found = []
    for option in schema.get("anyOf", []):
        found += _children(option)
    if schema.get("type") == "array" and isinstance(schema.get("items"), dict):
        found += [("[]" + suffix, name) for suffix, name in _children(schema["items"])]
    if schema.get("type") == "object" and isinstance(schema.get("additionalProperties"), dict):
        found += [(".<name>" + suffix, name) for suffix, name in _children(schema["additionalProperties"])]
    return found


def scenario_models() -> tuple[dict, list[tuple[str, str]]]:
    """The scenario's JSON schema, and (TOML path, model name) for every model in the order a file reads them."""
    from dmpc.scenarios.schema import Scenario

    schema = Scenario.model_json_schema()
    defs = schema.get("$defs", {})
    order: list[tuple[str, str]] = [("", "Scenario")]
    seen = {"Scenario": ""}
    queue = [("", schema)]
    while queue:
        path, model = queue.pop(0)
        for field, prop in model.get("properties", {}).items():
            for suffix, name in _children(prop):
                if name in seen:
                    continue
                child_path = f"{path}.{field}{suffix}".lstrip(".")
                seen[name] = child_path
                order.append((child_path, name))
                queue.append((child_path, defs[name]))
    return schema, order


def _nested_description(prop: dict, defs: dict) -> str:
    """A field without a description of its own that holds a model: that model's first sentence."""
    for _, name in _children(prop):
        text = " ".join(defs.get(name, {}).get("description", "").split())
        if text:
            end = re.search(r"[.:;](\s|$)", text)
            return text[: end.start()] if end else text
    return "-"


def _toml_heading(path: str) -> str:
    if not path:
        return "top level"
    table = path.replace("[]", "")
    return f"`[[{table}]]`" if path.endswith("[]") else f"`[{table}]`"


def render_scenario_reference() -> str:
    """Markdown: one section per model of the scenario schema, one row per field."""
    schema, order = scenario_models()
    defs = schema.get("$defs", {})
    lines = []
    for path, name in order:
        model = schema if name == "Scenario" else defs[name]
        lines += [f"## {_toml_heading(path)}: {name} {{ #{_anchor(name)} }}", ""]
        if model.get("description"):
            lines += [_rst_inline(" ".join(model["description"].split())), ""]
        if path:
            lines += [f"In a scenario file: `{path.replace('[]', '[i]')}`.", ""]
        required = set(model.get("required", []))
        lines += ["| field | type | default | constraints | description |", "|---|---|---|---|---|"]
        for field, prop in model.get("properties", {}).items():
            description = prop.get("description") or _nested_description(prop, defs)
            row = (f"`{field}`", _type_of(prop), _default(prop, field in required), "; ".join(_constraints(prop)) or "-", _rst_inline(description))
            lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
        lines.append("")
    missing = missing_fields("\n".join(lines))
    if missing:
        raise RuntimeError(f"the scenario reference leaves out {', '.join(missing)}")
    return "\n".join(lines)


def missing_fields(markdown: str) -> list[str]:
    """``Model.field`` of every field of every model a scenario file holds (the ``Scenario`` model and
    each model of its JSON schema) that ``markdown`` has no row for."""
    from pydantic import BaseModel

    from dmpc.scenarios import schema as module

    in_files = {"Scenario", *module.Scenario.model_json_schema().get("$defs", {})}
    missing = []
    for model in vars(module).values():
        if not (isinstance(model, type) and issubclass(model, BaseModel) and model.__name__ in in_files):
            continue
        section = re.search(rf"\{{ #{_anchor(model.__name__)} \}}\n(.*?)(?=\n## |\Z)", markdown, re.DOTALL)
        for field_name, info in model.model_fields.items():
            key = info.alias or field_name
            if section is None or f"| `{key}` |" not in section.group(1):
                missing.append(f"{model.__name__}.{key}")
    return missing


# --- the module list ----------------------------------------------------------------------------


def _summary(docstring: str | None) -> str:
    """A docstring's first paragraph, cut after a sentence once it passes 240 characters."""
    if not docstring:
        return "(no docstring)"
    text = " ".join(docstring.strip().split("\n\n")[0].split())
    if len(text) > 240:
        end = re.search(r"[.;] ", text[200:])
        text = text[: 200 + end.start() + 1] + " ..." if end else text
    text = re.sub(r":\w+:`~?\.?([\w.]+)`", lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)
    return text.replace("``", "`")


def installed_packages() -> dict[str, Path]:
    """Every installed package (pyproject's ``packages``) -> its directory in the checkout."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = package_dirs()
    found = {}
    for package in setuptools["packages"]:
        if package in mapping:
            found[package] = mapping[package]
        else:
            parent, _, leaf = package.rpartition(".")
            found[package] = mapping.get(parent, ROOT / parent.replace(".", "/")) / leaf
    return found


def modules() -> list[tuple[str, str, str]]:
    """(installed module name, file in the checkout, its docstring's summary) of every module."""
    found = []
    for package, directory in installed_packages().items():
        for path in sorted(directory.glob("*.py")):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            docstring = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
            found.append((name, str(path.relative_to(ROOT)), _summary(docstring)))
    return sorted(found)


def render_modules() -> str:
    lines = ["| module | file | its job |", "|---|---|---|"]
    lines += [f"| `{name}` | `{file}` | {_cell(job)} |" for name, file, job in modules()]
    return "\n".join(lines) + "\n"


# --- the bus roles ------------------------------------------------------------------------------


def render_bus_roles() -> str:
    """What each role declares, for a zone ``Z`` with one neighbour ``N``, under the prefix ``P``."""
    from dataclasses import fields

    from dmpc.messages import roles
    from dmpc.messages.keys import BusKeys

    keys = BusKeys("P")
    prefix = keys.prefix if hasattr(keys, "prefix") else "P"
    listed = [
        ("zone `Z`", roles.zone_role(keys, "Z", ["N"])),
        ("plant", roles.plant_role(keys)),
        ("coordinator", roles.coordinator_role(keys)),
        ("recorder (in the coordinator's process)", roles.recorder_role(keys)),
        ("dashboard (an observer)", roles.dashboard_role(keys)),
    ]
    kinds = [f.name for f in fields(roles.Role) if f.name not in ("role", "identity")]
    lines = ["| process | " + " | ".join(k.replace("_", " ") for k in kinds) + " |", "|---" * (len(kinds) + 1) + "|"]
    for title, role in listed:
        cells = []
        for kind in kinds:
            values = getattr(role, kind)
            shown = [f"`{str(v).replace(prefix + '/', 'P/', 1)}`" for v in values]
            cells.append("<br>".join(shown) if shown else "-")
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --- parts of the README, so they are written once ----------------------------------------------


def readme_section(heading: str) -> str:
    """The text of the README's ``## heading`` section, up to the next heading of its level."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.MULTILINE | re.DOTALL)
    if match is None:
        raise RuntimeError(f"README.md has no section '## {heading}'")
    return match.group(1)


def render_readme_commands() -> str:
    """The README's two commands, its first code block under "The two commands"."""
    block = re.search(r"^```bash\n.*?^```\n", readme_section("The two commands"), re.MULTILINE | re.DOTALL)
    if block is None:
        raise RuntimeError("README.md's 'The two commands' has no bash block")
    return block.group(0)


def render_run_files() -> str:
    """The README's table of what a run writes."""
    rows = [line for line in readme_section("What a run writes").splitlines() if line.startswith("|")]
    if len(rows) < 3:
        raise RuntimeError("README.md's 'What a run writes' has no table")
    return "\n".join(rows) + "\n"


# --- the command line ---------------------------------------------------------------------------


def render_cli_reference() -> str:
    """Every ``dmpc`` command's ``--help``, from the parser the command line itself builds."""
    import argparse
    import os

    from dmpc.cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "88"  # argparse wraps to the terminal; the page should not depend on it (88: the page's width)
    try:
        parser = build_parser()
        lines = ["```text", parser.format_help().rstrip(), "```", ""]
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                helps = {choice.dest: choice.help for choice in action._choices_actions}
                for name, sub in action.choices.items():
                    lines += [f"## `dmpc {name}`", ""]
                    if helps.get(name):
                        lines += [helps[name][0].upper() + helps[name][1:] + ".", ""]
                    lines += ["```text", sub.format_help().rstrip(), "```", ""]
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return "\n".join(lines)


# --- the run directory contract -----------------------------------------------------------------


def render_kpi_keys() -> str:
    tree = ast.parse((ROOT / "tests" / "contracts.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "ARCHITECTURE_KPI_KEYS" for t in node.targets):
            return ", ".join(f"`{k}`" for k in ast.literal_eval(node.value)) + "\n"
    raise RuntimeError("tests/contracts.py has no ARCHITECTURE_KPI_KEYS")


# --- the benchmark results ----------------------------------------------------------------------


def _figure(value) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else "-"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if value == 0:
            return "0"
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        if abs(value) < 0.01:
            return f"{value:.2e}"
        return f"{value:.3g}"
    if isinstance(value, list) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return ", ".join(_figure(v) for v in value[:12]) + (f", ... ({len(value)} values)" if len(value) > 12 else "")
    return _cell(str(value))


def _flatten(value, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, scalar or list of numbers) of a result's figures; rows of records become one line each."""
    if isinstance(value, dict):
        out = []
        for key, item in value.items():
            out += _flatten(item, f"{prefix}.{key}" if prefix else str(key))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = []
        for i, item in enumerate(value[:24]):
            out += _flatten(item, f"{prefix}[{i}]")
        if len(value) > 24:
            out.append((f"{prefix}[24:]", f"{len(value) - 24} more rows in the file"))
        return out
    return [(prefix, value)]


def result_files() -> list[Path]:
    return sorted(RESULTS.glob("*.json"))


def render_benchmark_results() -> str:
    """One section per result file: where it was measured, then its figures."""
    files = result_files()
    if not files:
        return "No result files in `benchmarks/results/` yet.\n"
    lines = []
    for path in files:
        document = json.loads(path.read_text())
        machine = document.get("machine") or {}
        lines += [f"### `{path.name}`", ""]
        lines += [
            f"- benchmark: `benchmarks/{document.get('benchmark', path.stem.split('.')[0])}.py`",
            f"- code version: `{document.get('code_version', 'not recorded')}`, measured {document.get('date', 'on an unrecorded date')}",
            f"- machine: {machine.get('cores', '?')} cores, {machine.get('cpu_model', 'CPU not recorded')}, Python {machine.get('python', '?')}, "
            f"{machine.get('platform', '')}" + (f", load average {machine['load_average']} when written" if machine.get("load_average") else ""),
        ]
        if document.get("command"):
            lines.append(f"- command: `{document['command']}`")
        if document.get("provenance_note"):
            lines.append(f"- note: {document['provenance_note']}")
        lines += ["", '??? note "figures"', "", "    | figure | value |", "    |---|---|"]
        for key, value in _flatten(document.get("results", {})):
            lines.append(f"    | `{_cell(key)}` | {_figure(value)} |")
        lines.append("")
    return "\n".join(lines)


PLANT_LABELS = {"own_model": "their own model", "stated_mismatch": "the stated mismatch", "heavy_leaky": "heavier slab, leakier facade"}
CONTROLLER_LABELS = {
    "no_disturbance_model": "no disturbance model",
    "offset_free": "offset-free",
    "identified_offset_free": "identified, offset-free",
    "baseline": "rule-based baseline",
}


def _result_document(benchmark: str, path: Path | None) -> dict | None:
    """The result file of ``benchmark`` (``path``, default benchmarks/results/<benchmark>.json); None when there is none."""
    path = path or RESULTS / f"{benchmark}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _no_result(benchmark: str) -> str:
    return f"No `benchmarks/results/{benchmark}.json` yet: run `benchmarks/{benchmark}.py`.\n"


def render_offset_free_table(path: Path | None = None) -> str:
    """benchmarks/results/offset_free.json as a table: a row per plant and controllers, a column per strategy."""
    document = _result_document("offset_free", path)
    if document is None:
        return _no_result("offset_free")
    results = document["results"]
    rows = results["rows"]
    strategies = [s for s in ("distributed", "decentralized", "centralized") if any(s in c for p in rows.values() for c in p.values())]
    lines = [
        f"{_figure(results['days'])} days; code `{document['code_version']}`, measured {document['date'][:10]}"
        + (f" ({results['runs_done']} of {results['runs_planned']} runs)" if results.get("runs_done", 0) < results.get("runs_planned", 0) else "")
        + f"; command `{document.get('command', 'benchmarks/offset_free.py')}`. Each cell: energy MJ, discomfort K h, closed-loop cost"
        + " (and solver failures where there were any).",
        "",
        "| plant | controllers | " + " | ".join(strategies) + " |",
        "|---|---|" + "---|" * len(strategies),
    ]
    for plant, by_controllers in rows.items():
        for controllers in CONTROLLER_LABELS:
            if controllers not in by_controllers:
                continue
            cells = []
            for strategy in strategies:
                kpis = by_controllers[controllers].get("rule-based" if controllers == "baseline" else strategy)
                if kpis is None:
                    cells.append("-")
                    continue
                cell = f"{kpis['energy_kJ'] / 1000.0:,.1f} MJ, {kpis['discomfort_Kh']:.3g} K h, {kpis['closed_loop_cost']:,.1f}"
                cells.append(cell + (f", {kpis['solver_failures']} failures" if kpis.get("solver_failures") else ""))
            if controllers == "baseline":
                cells = [cells[0]] + ["(the same)"] * (len(cells) - 1)
            lines.append(f"| {PLANT_LABELS.get(plant, plant)} | {CONTROLLER_LABELS[controllers]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


ENERGYPLUS_CASES = {
    "native": "the IDF's own control",
    "rule-based": "dmpc rule-based",
    "decentralized": "decentralized MPC",
    "distributed": "distributed MPC",
    "centralized": "centralized MPC",
    "identified": "distributed MPC, identified models",
    "gains": "distributed MPC, the IDF's hourly gains",
}


def render_energyplus_table(path: Path | None = None) -> str:
    """benchmarks/results/energyplus_week.json as a table: a row per case, over its whole run and
    (where the runs differ in length) over the common first period."""
    document = _result_document("energyplus_week", path)
    if document is None:
        return _no_result("energyplus_week")
    results = document["results"]
    rows = results["rows"]
    common_days = results["common_steps"] * 900.0 / 86400.0
    common = any(row["whole_run"]["steps"] != results["common_steps"] for row in rows.values())

    def versus(x) -> str:
        return "-" if x is None else f"{100.0 * x:+.1f} %"

    header = "| case | days | HVAC kWh | vs native | K h per zone | worst zone, K h |"
    if common:
        header += f" first {_figure(common_days)} days: HVAC kWh | vs native | K h per zone |"
    header += " computation s | solver failures |"
    lines = [
        f"Code `{document['code_version']}`, measured {document['date'][:10]}; command `{document.get('command', 'benchmarks/energyplus_week.py')}`."
        f" HVAC energy: {' + '.join(results['hvac_meters'])} (EnergyPlus's meters); discomfort: K h per zone against the IDF's own thermostat band"
        + (f"; *first {_figure(common_days)} days*: every case over the shortest run's period." if common else "."),
        "",
        header,
        "|" + "---|" * (header.count("|") - 1),
    ]
    for name, row in rows.items():
        w, c = row["whole_run"], row["common_period"]
        worst = max(w["discomfort_Kh_by_zone"].items(), key=lambda item: item[1])
        line = (
            f"| {ENERGYPLUS_CASES.get(name, name)} | {_figure(row['days'])} | {w['hvac_kWh']:,.1f} | {versus(w['hvac_vs_native'])} | "
            f"{w['discomfort_Kh_per_zone']:.2f} | {worst[0]} {worst[1]:.2f} |"
        )
        if common:
            line += f" {c['hvac_kWh']:,.1f} | {versus(c['hvac_vs_native'])} | {c['discomfort_Kh_per_zone']:.2f} |"
        lines.append(line + f" {row['computation_s']:,.0f} | {row['solver_failures']} |")
    return "\n".join(lines) + "\n"


def render_fault_table(path: Path | None = None) -> str:
    """benchmarks/results/faults.json as a table: a row per fault test, with what the test measured and its result."""
    document = _result_document("faults", path)
    if document is None:
        return _no_result("faults")
    results = document["results"]
    rows = results["rows"]
    failed = [r for r in rows if r["result"] not in ("passed", "skipped")]
    lines = [
        f"Code `{document['code_version']}`, measured {document['date'][:10]}; command `{document.get('command', 'benchmarks/faults.py')}`"
        + ("" if results.get("long_tests") else " (without the tests marked long)")
        + f"; {len(rows)} fault test{'' if len(rows) == 1 else 's'}, "
        + (f"**{len(failed)} failed**." if failed else "every one passed." if all(r["result"] == "passed" for r in rows) else "none failed.")
        + " *Detected after*: from the injection to the run's first sign of it (events.jsonl's or the record's times);"
        + " *steps lost*: steps the building ran that the record or timeseries.csv lacks (a step the plant ran alone and recorded as such is not lost).",
        "",
        "| fault | detected after | outcome | steps lost | what the run did | test |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        test = row["test"].split("::")[-1]
        detected = "-" if row["detected_after_s"] is None else f"{row['detected_after_s']:.2f} s"
        lost = "-" if row["steps_lost"] is None else str(row["steps_lost"])
        lines.append(
            f"| {_cell(row['fault'] or test)} | {detected} | {row['outcome'] or '-'} | {lost} | {_cell(row.get('note') or '')} | `{test}`: {row['result']} |"
        )
    return "\n".join(lines) + "\n"


# --- the hook -----------------------------------------------------------------------------------

GENERATORS = {
    "scenario-reference": render_scenario_reference,
    "cli-reference": render_cli_reference,
    "readme-commands": render_readme_commands,
    "run-files": render_run_files,
    "modules": render_modules,
    "bus-roles": render_bus_roles,
    "kpi-keys": render_kpi_keys,
    "benchmark-results": render_benchmark_results,
    "offset-free-table": render_offset_free_table,
    "fault-table": render_fault_table,
    "energyplus-table": render_energyplus_table,
    "energyplus-gains-table": lambda: render_energyplus_table(RESULTS / "energyplus_week.gains.json"),
}


def include(path: str) -> str:
    text = (ROOT / path).read_text(encoding="utf-8")
    return re.sub(r"^(#+) ", r"\1# ", text, flags=re.MULTILINE)


def expand(markdown: str) -> str:
    """``markdown`` with every marker replaced by what it asks for."""

    def replace(match: re.Match) -> str:
        kind, name = match.groups()
        if kind == "include":
            return include(name)
        if name not in GENERATORS:
            raise RuntimeError(f"unknown generated part {name!r} (known: {', '.join(GENERATORS)})")
        return GENERATORS[name]()

    return MARKER.sub(replace, markdown)


def on_config(config):
    stage_packages()
    return config


# Staged once more when MkDocs loads this hook, before any plugin's on_config: mkdocstrings settles its
# search paths then, and one that does not exist yet (a fresh checkout) finds no package.
stage_packages()


def on_page_markdown(markdown, page, config, files):
    return expand(markdown)


def on_serve(server, config, builder):
    for watched in (ROOT / "scenarios" / "schema.py", RESULTS):
        server.watch(str(watched))
    return server
