"""The command line speaks one language (README "Conventions"), checked over every command by
walking the click tree, and the old spellings still work for one minor version, with a warning."""

from __future__ import annotations

import json
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.cli._common import REMOVED_IN, deprecated_option, from_deprecated

REPO = Path(__file__).resolve().parents[1]
#: commands that draw a progress bar (tqdm over scenes): each takes --quiet, and no other does
BAR_COMMANDS = {"synth", "eval-grasps", "build-dataset", "export graspnet", "review", "check-xarm"}
#: commands that print a summary worth parsing: they offer --json (stdout holds only the JSON)
JSON_COMMANDS = {"import", "info", "info-scenes", "validate", "eval-grasps", "rcv eval", "rcv detect", "check-xarm",
                 "plane"}
#: commands that take --catalogue (the class catalogue YAML, README "Conventions"); "rcv labels" and
#: "rcv train" take it too
CATALOGUE_COMMANDS = {"synth", "label", "label-export", "label-import", "grasps", "eval-grasps", "rcv detect",
                      "build-dataset"}
#: commands with an --out that resume into it in place and never replace it (no --overwrite);
#: every other command with an --out replaces it only with --overwrite (goalgrasp_data/outputs.py)
IN_PLACE_COMMANDS = {"synth", "build-dataset"}
#: option names that used to mean "write a file here" or were ambiguous, now only hidden aliases
OLD_NAMES = {"--save", "--config", "--device"}


def _leaves(group: click.Group, prefix: str = ""):
    for name, cmd in sorted(group.commands.items()):
        full = f"{prefix}{name}"
        if isinstance(cmd, click.Group):
            yield from _leaves(cmd, full + " ")
        else:
            yield full, cmd


LEAVES = dict(_leaves(main))


def _visible(cmd):
    return [p for p in cmd.params if isinstance(p, click.Option) and not p.hidden]


def test_the_tree_has_every_command():
    assert {"synth", "info-scenes", "grasps", "eval-grasps", "rcv labels", "rcv train", "rcv detect", "rcv eval",
            "build-dataset", "validate", "info", "export graspnet", "review", "check-xarm", "replay-xarm",
            "label", "label-export", "label-import", "import", "plane"} <= set(LEAVES)


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_command_follows_the_conventions(name):
    cmd = LEAVES[name]
    opts = {o: p for p in _visible(cmd) for o in p.opts}
    # every visible option says what it does
    assert all((p.help or "").strip() for p in _visible(cmd)), [p.name for p in _visible(cmd) if not p.help]
    # --quiet on every command with a bar
    assert ("--quiet" in opts) == (name in BAR_COMMANDS)
    # --json: machine-readable stdout, on the commands that print a summary
    assert ("--json" in opts) == (name in JSON_COMMANDS)
    if "--json" in opts:
        j = opts["--json"]
        assert j.is_flag or j.flag_value == "-"          # a flag (or the transitional optional value)
    # what a command writes is --out; the old spellings are hidden aliases only
    assert not (OLD_NAMES - {"--device"}) & set(opts)
    if "--device" in opts:
        assert "torch" in opts["--device"].help.lower()
    for p in cmd.params:
        if isinstance(p, click.Option) and p.hidden:
            assert set(p.opts) <= OLD_NAMES | {"--json"}, p.opts
    # an option whose value names a file or folder written is --out
    writes = [p for p in _visible(cmd) if p.name in ("out", "save", "json_out", "output")]
    assert all(p.opts == ["--out"] for p in writes)
    if "--out" in opts:
        assert ("--overwrite" in opts) == (name not in IN_PLACE_COMMANDS), name


def test_commands_that_need_classes_take_a_catalogue():
    have = {n for n, c in LEAVES.items() if any("--catalogue" in p.opts for p in _visible(c))}
    assert CATALOGUE_COMMANDS <= have, CATALOGUE_COMMANDS - have
    for n in have:
        p = next(p for p in _visible(LEAVES[n]) if "--catalogue" in p.opts)
        assert "catalogue" in p.help.lower() and "categories.yaml" in p.help, n


def test_readme_states_the_conventions():
    text = (REPO / "README.md").read_text()
    sec = text[text.index("## Conventions"):]
    for word in ("--out", "--json", "--quiet", "--device", "--pipeline", "--grasp-config", "--catalogue", "Exit codes",
                 REMOVED_IN):
        assert word in sec


@pytest.mark.parametrize("args, old", [
    (["review", "{tmp}", "--save", "{tmp}/x.rrd"], "--save"),
    (["check-xarm", "{tmp}", "--device", "xarm7", "--out", "{tmp}/x.json"], "--device"),
    (["grasps", "{tmp}", "--config", str(REPO / "pipelines" / "grasp.yaml"), "--out", "{tmp}/g.npz"], "--config"),
    (["eval-grasps", "{tmp}", "--json", "{tmp}/e.json"], "--json FILE"),
    (["rcv", "eval", "{tmp}", "--json", "{tmp}/e.json"], "--json FILE"),
])
def test_old_spellings_warn_and_are_still_accepted(tmp_path, args, old):
    """Each old spelling parses (no usage error), warns on stderr naming the new one, and the
    command then fails on its real problem (an empty folder), not on the option."""
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, res.output
    assert f"{old} is deprecated" in res.stderr and REMOVED_IN in res.stderr
    assert "No such option" not in res.stderr and "error:" in res.stderr


def test_a_deprecated_spelling_hands_its_value_to_the_new_option():
    @click.command()
    @click.option("--out", default=None, help="x")
    @deprecated_option("--save", "--out")
    def cmd(out):
        click.echo(json.dumps(from_deprecated("--out", out)))

    r = CliRunner().invoke(cmd, ["--save", "a.rrd"])
    assert r.exit_code == 0 and json.loads(r.stdout) == "a.rrd" and "--save is deprecated" in r.stderr
    r = CliRunner().invoke(cmd, ["--out", "b.rrd"])
    assert json.loads(r.stdout) == "b.rrd" and r.stderr == ""
    r = CliRunner().invoke(cmd, ["--out", "b.rrd", "--save", "a.rrd"])
    assert r.exit_code == 2 and "once" in r.stderr

