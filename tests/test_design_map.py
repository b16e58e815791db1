"""docs/design.md's map (command → package → rule file) agrees with the code it describes.

The table is read from the Markdown; the commands and their modules come from
``slamperf.cli.COMMANDS``, and which rule calls which command from the ``shell:`` text of
``workflow/rules/*.smk``. A command, package or rule added, moved or renamed without the
map fails here.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

from slamperf.cli import COMMANDS

REPO = Path(__file__).resolve().parents[1]
DESIGN = REPO / "docs" / "design.md"
RULES = REPO / "workflow" / "rules"
MAP_HEADING = "## The map: command → package → rule file → inputs → outputs"


def map_rows(text: str) -> list[list[str]]:
    """Cells of the map table's data rows (header and separator dropped)."""
    section = text.split(MAP_HEADING, 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]


def rule_commands(rules_dir: Path = RULES) -> dict[str, dict[str, set[str]]]:
    """command -> rule file -> rules whose shell calls ``slamperf <command>``."""
    calls: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    for path in sorted(rules_dir.glob("*.smk")):
        code = "\n".join(
            line for line in path.read_text().splitlines() if not line.lstrip().startswith("#")
        )
        blocks = re.split(r"^\s*rule (\w+):", code, flags=re.M)[1:]
        for name, body in zip(blocks[::2], blocks[1::2], strict=True):
            shell = body.split("shell:", 1)[1] if "shell:" in body else ""
            commands = set(re.findall(r"\bslamperf ([a-z][a-z-]*)", shell))
            assert len(commands) == 1, f"{path.name}: rule {name} calls {commands or 'no'} command"
            calls[commands.pop()][path.name].add(name)
    return calls


def _rule_cell(cell: str) -> dict[str, set[str]]:
    """``a.smk (r1, r2), b.smk (r3)`` -> {a.smk: {r1, r2}, b.smk: {r3}}; ``–`` -> {}."""
    found = re.findall(r"`([\w.]+\.smk)` \(([^)]*)\)", cell)
    return {name: {r.strip() for r in rules.split(",")} for name, rules in found}


def test_map_lists_every_command_in_registry_order_with_its_package() -> None:
    rows = map_rows(DESIGN.read_text())
    commands = [re.match(r"`([a-z-]+)`", row[0]).group(1) for row in rows]
    assert commands == list(COMMANDS)
    for command, row in zip(commands, rows, strict=True):
        package = COMMANDS[command][0].split(".")[1]
        assert row[1] == f"`slamperf/{package}/`", command
        assert all(cell and cell != "–" for cell in row[3:5]), f"{command}: inputs/outputs"


def test_map_names_the_rule_files_and_rules_that_call_each_command() -> None:
    calls = rule_commands()
    rows = {re.match(r"`([a-z-]+)`", row[0]).group(1): row for row in map_rows(DESIGN.read_text())}
    assert set(calls) <= set(COMMANDS), f"rules call unknown commands {set(calls) - set(COMMANDS)}"
    for command, row in rows.items():
        assert _rule_cell(row[2]) == dict(calls.get(command, {})), command
    listed = {name for row in rows.values() for name in _rule_cell(row[2])}
    on_disk = {p.name for p in RULES.glob("*.smk")} - {"common.smk"}
    assert listed == on_disk


def test_rule_files_are_named_as_the_command_they_call() -> None:
    """stage = rule file = command; ``split`` (a re-split of the label table) is in label.smk."""
    for command, files in rule_commands().items():
        allowed = {command} | ({"label"} if command == "split" else set())
        assert {name.removesuffix(".smk") for name in files} <= allowed, (command, files)


def test_the_rule_parser_sees_a_rule_calling_two_commands(tmp_path: Path) -> None:
    (tmp_path / "x.smk").write_text(
        "# rule fake: slamperf synth\nrule a:\n    shell:\n        'slamperf synth > {log}'\n"
        "rule b:\n    shell:\n        'slamperf slam run && slamperf label build'\n"
    )
    try:
        rule_commands(tmp_path)
    except AssertionError as err:
        assert "x.smk: rule b calls" in str(err)
    else:
        raise AssertionError("a rule calling two commands was not refused")
    (tmp_path / "x.smk").write_text(
        "rule a:\n    shell:\n        'slamperf synth --out {output}'\n"
    )
    assert rule_commands(tmp_path) == {"synth": {"x.smk": {"a"}}}
