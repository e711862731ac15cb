"""``--help`` is plain text for people: no reST markup, examples on their own lines, defaults shown."""

from __future__ import annotations

import re

import pytest

from dad_hil import cli
from dad_hil.commands import COMMANDS
from dad_hil.commands._help import plain

_MARKUP = re.compile(r"``|:(?:mod|func|class|meth|data|attr|exc|ref):`|::\s*$", re.M)


def _help(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as stop:
        cli.main([*argv, "--help"])
    assert stop.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", [c.name for c in COMMANDS])
def test_every_command_help_is_plain_text_with_defaults(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    text = _help(capsys, name)
    assert not _MARKUP.search(text), _MARKUP.search(text)
    assert "(default: config)" not in text  # a default names its value or the config key
    if "--series" in text:
        assert re.search(r"--series \{npz,csv\}\s+.*\(default: npz\)", text)
    if "--duration S" in text and name in ("run", "simulate", "compare"):
        assert "control.duration_s, 60.0 in the shipped config" in " ".join(text.split())


def test_top_level_help_is_plain(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(capsys)
    assert not _MARKUP.search(text)
    assert all(f"    {c.name}" in text for c in COMMANDS)


def test_an_example_stays_on_a_line_of_its_own(capsys: pytest.CaptureFixture[str]) -> None:
    lines = _help(capsys, "sweep").splitlines()
    example = (
        "  dad-hil sweep rig.gear.backlash_deg=0.25,0.5,1,2 rig.pendulum.mass_kg=0.15,0.3,0.45 --duration 60"
    )
    at = lines.index(example)
    end = lines.index("", at)  # the example block ends at a blank line, as it began
    block = lines[at:end]
    assert lines[at - 1] == "" and len(block) == 3
    assert block[1].startswith("  dad-hil sweep rig.gear.backlash_deg=0.5,1 --sample ")
    assert all(line.startswith("  ") for line in block)  # each example on lines of its own


def test_plain_removes_roles_literals_and_double_colons() -> None:
    assert plain("see :func:`~dad_hil.loop.run.run_rig` and :mod:`dad_hil.commands`") == (
        "see run_rig and dad_hil.commands"
    )
    assert plain("``--out DIR`` writes **all** of it::") == "--out DIR writes all of it:"
    assert plain('JSON: ``{"a":\n 1}``') == 'JSON: {"a":\n 1}'
