"""What every ``gg-data`` command shares: the conventions of the README's "Conventions" section.

* ``--out PATH`` names what a command writes (a file or a folder); a command replaces only what
  it wrote itself: an existing ``--out`` needs ``--overwrite`` unless it is the command's own
  unchanged output folder, and is never one that is, holds or lies in an input
  (``goalgrasp_data.outputs``, ``out_checked``). ``--json`` prints a
  machine-readable summary on stdout (and nothing else there), ``--quiet`` turns progress bars
  off on the commands that draw one (the summary is the command's result and stays),
  ``--device`` is a torch device,
  ``--pipeline`` a build pipeline YAML, ``--grasp-config`` a grasp config YAML (gripper, grasp).
* Exit codes: 0 done; 1 the command ran and found problems (``validate``); 2 bad input or a
  failure before any work was kept; ``EXIT_PARTIAL`` (3) the command finished what it could
  but some items failed (listed on stderr).
* Old spellings stay for one minor version as hidden options that warn on stderr
  (``deprecated_option``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from goalgrasp_data.errors import GGDataError

#: the version in which the deprecated spellings go
REMOVED_IN = "0.3.0"
#: exit status of a command that finished everything it could but left scenes out: a build with
#: failed scenes, or info / export / review that met damaged or unreadable scenes (2 is an error
#: that stopped the command, 1 a validate that found problems)
EXIT_PARTIAL = 3


def fail(e: Exception | str, code: int = 2):
    """Print ``error: ...`` on stderr and exit with ``code`` (2: bad input)."""
    click.echo(f"error: {e}", err=True)
    sys.exit(code)


def quiet_option(f):
    """``--quiet``: no progress bars (the summary stays: it is the command's result)."""
    return click.option("--quiet", "-q", is_flag=True, help="No progress bars (the summary is still printed).")(f)


def json_option(f):
    """``--json``: print the summary as JSON on stdout instead of text."""
    return click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout (nothing else).")(f)


class Echo:
    """``echo(msg)`` for a command's text summary: silent under ``--json`` (stdout then holds the
    JSON only); ``echo.err(msg)`` always prints on stderr."""

    def __init__(self, as_json: bool = False):
        self.silent = as_json

    def __call__(self, msg: str = "") -> None:
        if not self.silent:
            click.echo(msg)

    @staticmethod
    def err(msg: str) -> None:
        click.echo(msg, err=True)


def deprecated_option(old: str, new: str, **kw):
    """A hidden option spelt the old way (``old``, e.g. ``--save``) for the option ``new`` (e.g.
    ``--out``): it warns on stderr and its value is taken by ``from_deprecated(new, value)``."""

    def remember(ctx, param, value):
        if value is not None and value is not False and value != ():
            click.echo(f"warning: {old} is deprecated and goes in {REMOVED_IN}; use {new}", err=True)
            ctx.meta.setdefault("gg_data.deprecated", {})[new] = value
        return value

    return click.option(old, hidden=True, expose_value=False, callback=remember, **kw)


def from_deprecated(new: str, value):
    """``value`` of option ``new``, or the value given under its deprecated spelling."""
    given = click.get_current_context().meta.get("gg_data.deprecated", {})
    if new in given:
        if value not in (None, False):
            fail(f"give {new} once (it was also given under its old spelling)")
        return given[new]
    return value


def need(value, option: str):
    """A required option that may also come from its deprecated spelling."""
    if value is None:
        fail(f"missing option {option}")
    return value


def write_json_atomic(path: str | Path, data: dict) -> None:
    """Write ``data`` as JSON to ``path`` atomically (a staging file beside it, fsync, rename; the
    parent folder is created). A failed write (full disk, read-only folder) exits 2 with the
    message naming ``path``, which is then left as it was. Check ``path`` with ``out_checked`` first."""
    from goalgrasp_data.outputs import Staged

    try:
        with Staged(Path(path).absolute(), "", "file", {"overwrite": True}) as tmp:
            tmp.write_text(json.dumps(data, indent=1))
    except GGDataError as e:
        fail(e)


def print_json(data) -> None:
    click.echo(json.dumps(data, indent=1))


def overwrite_option(f):
    """``--overwrite``: replace an existing ``--out`` that is not this command's own output
    (atomically; never one that is, holds or lies inside an input; ``goalgrasp_data.outputs``)."""
    return click.option("--overwrite", is_flag=True,
                        help="Replace an existing --out (atomically; never one that is, holds or lies inside an "
                             "input of the command).")(f)


def given_paths(*values) -> list[str]:
    """Those of ``values`` that name an existing file or folder (an option like ``--boxes`` takes
    a file or a keyword): the inputs ``out_checked`` protects."""
    import os

    return [v for v in values if isinstance(v, (str, Path)) and os.path.lexists(v)]


def out_checked(out, *, command: str, inputs=(), walks=(), overwrite: bool = False, kind: str = "dir", own=None):
    """``outputs.check_out`` for a command: exit 2 with its message when ``out`` is refused
    (README "Conventions": a command replaces only what it wrote itself). Returns ``out``."""
    from goalgrasp_data.outputs import check_out

    if out is None:
        return None
    try:
        check_out(out, command=command, inputs=inputs, walks=walks, overwrite=overwrite, kind=kind, own=own)
    except GGDataError as e:
        fail(e)
    return out


def scene_dirs(folder: str | Path, limit: int | None = None, hint: str = "") -> list[Path]:
    """The ``scene_*`` capture folders of ``folder`` (sorted), or exit 2 naming the folder."""
    dirs = sorted(p for p in Path(folder).glob("scene_*") if p.is_dir())[:limit]
    if not dirs:
        fail(GGDataError(f"{folder}: no scene_* folders{hint}"))
    return dirs


def json_or_out_option(f):
    """``--json`` of a command that also writes a results file with ``--out``: alone it prints the
    summary as JSON on stdout; followed by a file name (the old spelling) it writes that file and
    warns."""
    return click.option("--json", "json_arg", is_flag=False, flag_value="-", default=None, metavar="",
                        help="Print the summary as JSON on stdout (nothing else). The old `--json FILE` still "
                             "writes FILE, with a warning: use --out FILE.")(f)


def json_or_out(json_arg: str | None, out: str | None) -> tuple[str | None, bool]:
    """``--json`` alone prints JSON on stdout; the old ``--json FILE`` writes FILE (deprecated,
    warns). Returns (the file to write or None, whether to print JSON)."""
    if json_arg is None or json_arg == "-":
        return out, json_arg == "-"
    Echo.err(f"warning: --json FILE is deprecated and goes in {REMOVED_IN}; use --out FILE (--json alone prints "
             "the summary as JSON)")
    if out is not None:
        fail("give the results file once: --out FILE")
    return json_arg, False


def report_damaged(damaged: dict, what: str) -> None:
    """List the scenes a reader skipped (file and scene in each message) and exit ``EXIT_PARTIAL``."""
    if not damaged:
        return
    for sid, why in sorted(damaged.items()):
        click.echo(f"damaged {sid}: {why}", err=True)
    click.echo(f"{len(damaged)} damaged or unreadable scenes left out of the {what}: "
               f"{', '.join(sorted(damaged))}", err=True)
    sys.exit(EXIT_PARTIAL)


CATALOGUE_HELP = ("Catalogue YAML of the object classes: each class's shape class, grasp parameters and size "
                  "range (docs/catalogue.md; e.g. pipelines/examples/my_objects.yaml). Default: "
                  "pipelines/categories.yaml, the synthetic categories.")


def catalogue_option(f):
    """``--catalogue FILE``: the class catalogue (``synth.catalogue.load_catalogue``; None: the default)."""
    return click.option("--catalogue", "catalogue_file", type=click.Path(dir_okay=False, exists=True), default=None,
                        help=CATALOGUE_HELP)(f)



def profile_option(f):
    """``--profile``: the seconds each stage of the command took, on stderr (stdout unchanged)."""
    return click.option("--profile", is_flag=True,
                        help="Print the seconds each stage took (start-up and imports included) on stderr.")(f)


def _process_age() -> float | None:
    """Seconds since this process started (Linux ``/proc``), or None where that is not known."""
    import os

    try:
        start_ticks = float(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(uptime - start_ticks / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError):
        return None


class Stages:
    """Wall seconds per stage of one command (``--profile``): ``with stages("read capture"):``
    times a block, ``stages.add(name, seconds)`` records a time measured inside a stage (shown
    indented under it), ``stages.report()`` prints them on stderr, the first row being the
    interpreter's start and the imports before the command ran. Does nothing when off."""

    def __init__(self, on: bool):
        self.on = bool(on)
        self.rows: list[tuple[str, float, int]] = []
        if self.on:
            age = _process_age()
            if age is not None:
                self.rows.append(("start-up (interpreter, imports of gg-data)", age, 0))

    def __call__(self, name: str):
        import contextlib
        import time

        @contextlib.contextmanager
        def timed():
            at = len(self.rows)
            if self.on:
                self.rows.append((name, float("nan"), 0))      # its place, before what is added inside
            t0 = time.perf_counter()
            try:
                yield
            finally:
                if self.on:
                    self.rows[at] = (name, time.perf_counter() - t0, 0)

        return timed()

    def add(self, name: str, seconds: float) -> None:
        if self.on:
            self.rows.append((name, float(seconds), 1))

    def report(self) -> None:
        if not self.on:
            return
        width = max([len(n) + 2 * d for n, _, d in self.rows] + [10])
        for name, s, depth in self.rows:
            click.echo(f"profile: {'  ' * depth}{name:<{width - 2 * depth}} {s:8.3f} s", err=True)
        age = _process_age()
        if age is not None:
            click.echo(f"profile: {'total (process so far)':<{width}} {age:8.3f} s", err=True)
