"""Helpers shared by the subcommands: config loading with overrides, output folders, printing."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dad_hil.config import Config
from dad_hil.config_layers import LayeredConfig, load_layers
from dad_hil.control.allocations import ALLOCATIONS
from dad_hil.errors import DadHilError, UsageError
from dad_hil.results.output import ensure_out_dir, json_safe


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def add_cluster_args(p: argparse.ArgumentParser, what: str) -> None:
    """``--scheduler ADDRESS`` and ``--workers N``: where ``what`` runs on Dask (``sweep``, ``analyze``)."""
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help=f"{what} on this Dask scheduler (e.g. tcp://host:8786)"
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        metavar="N",
        help=f"{what} on a Dask LocalCluster of N worker processes (default: one per core)",
    )


def check_cluster_args(args: argparse.Namespace) -> None:
    """UsageError for ``--workers`` beside ``--scheduler`` (the cluster has its own workers)."""
    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers: not with --scheduler (the cluster has its workers)")


def add_config_arg(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` (repeatable: overlays, later wins) and ``--set KEY=VALUE`` (repeatable).

    The rules are :mod:`dad_hil.config_layers`'; :func:`load` reads what these give.
    """
    p.add_argument(
        "--config",
        "-c",
        metavar="FILE",
        action="append",
        help="rig config YAML; repeat it to lay partial overlays over it, later wins"
        " (default: the shipped emulated rig, config/default.yaml; a file without both rig: and"
        " control: is an overlay over that default)",
    )
    p.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        dest="set",
        help="set one dotted config key after the files, value read as YAML, repeatable"
        " (e.g. --set rig.gear.backlash_deg=0.5)",
    )


def load(args: argparse.Namespace) -> Config:
    """The config of ``--config`` (repeatable) and ``--set`` (repeatable); the default when neither."""
    return load_layered(args).config


def load_layered(args: argparse.Namespace, files: Sequence[str] = ()) -> LayeredConfig:
    """:func:`load`, with the list of layers it merged (``files`` come before ``--config``'s).

    The one helper behind every command that takes a config: call it (or :func:`load`) with the
    namespace of a parser that had :func:`add_config_arg`.
    """
    paths = [*files, *(getattr(args, "config", None) or ())]
    return load_layers(paths, getattr(args, "set", None) or ())


def add_allocation_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """``--allocation NAME``, one of the allocations the law knows (default: None, the config's)."""
    p.add_argument("--allocation", choices=[a.value for a in ALLOCATIONS], help=help_text)


def add_series_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """``--series npz|csv``: the time-series file format of the output folder."""
    p.add_argument("--series", choices=("npz", "csv"), default="npz", help=help_text)


def default_out(command: str) -> Path:
    """Default output folder: ./dad-hil-runs/<command>-<timestamp>."""
    return Path("dad-hil-runs") / f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"


def out_dir(args: argparse.Namespace, command: str) -> Path:
    """The output folder of ``--out`` (default: :func:`default_out`), created and empty.

    Nothing already written is overwritten: when the folder exists with files in it (an earlier
    run's ``--out``, or two runs started in the same second), the next free ``<folder>-2``,
    ``-3``, ... is used instead, and for an ``--out`` the user named a note says so.
    """
    wanted = Path(args.out) if args.out else default_out(command)
    path = fresh_dir(wanted, reuse_empty=bool(args.out))
    if args.out and path != wanted:
        print(f"dad-hil: note: {wanted} already holds files; writing to {path}", file=sys.stderr)
    return path


def fresh_dir(path: Path, *, reuse_empty: bool = True) -> Path:
    """A new folder: ``path``, or the first free ``path-N``; created.

    ``reuse_empty``: an existing empty ``path`` is taken (a folder the user made for it). Else
    only a folder this call creates is taken (``mkdir`` fails if it exists), so two runs started
    in the same second cannot share one.
    """
    if path.exists() and not path.is_dir():
        raise DadHilError(f"{path}: output path exists and is not a folder")
    if reuse_empty and path.is_dir() and not any(path.iterdir()):
        return path
    for n in range(1, 1000):
        candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
        try:
            candidate.mkdir(parents=True)
        except FileExistsError:
            continue
        except OSError as exc:
            raise DadHilError(f"{candidate}: cannot create output folder: {exc.strerror}") from exc
        return candidate
    raise DadHilError(f"{path}: it and {path.name}-2 ... -999 all exist; choose another --out")


def optional_dir(path: str | None) -> Path | None:
    """The folder of an optional ``--out``/``--plot`` option, created; None when not given."""
    return ensure_out_dir(Path(path)) if path else None


def print_json(obj: Any) -> None:
    """Strict JSON on stdout, nothing else."""
    sys.stdout.write(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def fmt_value(v: Any) -> str:
    """Human formatting of a metric value."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return " / ".join(fmt_value(x) for x in v)
    return str(v)


def print_metrics_table(columns: Mapping[str, Mapping[str, Any]], keys: tuple[str, ...]) -> None:
    """Metrics side by side, one row per key."""
    names = list(columns)
    width = max(len(k) for k in keys) + 2
    print(" " * width + "".join(f"{n:>22}" for n in names))
    for k in keys:
        print(f"{k:<{width}}" + "".join(f"{fmt_value(columns[n].get(k)):>22}" for n in names))


def print_measured_truth_table(
    columns: Mapping[str, Mapping[str, Any]], keys: tuple[str, ...], extra_truth_keys: tuple[str, ...] = ()
) -> None:
    """Metrics of several runs side by side, each run as a "measured" and a "truth" sub-column.

    ``columns`` maps a run's label to its metrics (measured at the top level, plant truth in a
    ``truth`` section; a run without one shows "—" as truth). List values (one per drive) get a
    row per element. ``extra_truth_keys`` are truth-only rows appended at the end.
    """
    cell = 11
    span = 2 * cell + 1
    rows: list[tuple[str, list[str]]] = []
    for k in (*keys, *extra_truth_keys):
        first = next(iter(columns.values()))
        sample = first.get("truth", {}).get(k) if k in extra_truth_keys else first.get(k)
        n_items = len(sample) if isinstance(sample, list) else 0
        for idx in range(n_items) if n_items else [None]:
            name = k if idx is None else f"{k}[{idx + 1}]"
            cells = []
            for m in columns.values():
                truth = m.get("truth", {})
                pair = (None if k in extra_truth_keys else m.get(k), truth.get(k))
                for v in pair:
                    if idx is not None and isinstance(v, list):
                        v = v[idx]
                    cells.append(fmt_value(v))
            rows.append((name, cells))
    width = max(len(name) for name, _ in rows) + 2
    labels = [n if len(n) <= span else n[: span - 1] + "…" for n in columns]
    print(" " * width + "".join(f" {n:^{span}}" for n in labels))
    print(" " * width + "".join(f" {'measured':>{cell}} {'truth':>{cell}}" for _ in labels))
    for name, cells in rows:
        pairs = [cells[i : i + 2] for i in range(0, len(cells), 2)]
        print(f"{name:<{width}}" + "".join(f" {a:>{cell}} {b:>{cell}}" for a, b in pairs))


def wrote_line(paths: Sequence[Path | str], folder: Path | None = None) -> str:
    """The one line that says what a command wrote and where: ``wrote 4 files to DIR: a, b, ...``.

    ``folder``: the output folder they are in (named once, the files by name); None: the one
    folder they share, if they do, else every full path.
    """
    if not paths:
        return "wrote nothing"
    parents = {Path(p).parent for p in paths}
    # One folder is named once; files in several (a --log beside an --out) are named in full.
    folder = parents.pop() if len(parents) == 1 and folder in (None, *parents) else None
    names = [Path(p).name if folder is not None and Path(p).parent == folder else str(p) for p in paths]
    if len(names) > 8:  # a whole comparison: the folder and a few names say enough
        names = [*names[:6], f"... ({len(names) - 6} more)"]
    where = f" to {folder}" if folder is not None else ""
    total = sum(Path(p).stat().st_size for p in paths if Path(p).is_file())
    return (
        f"wrote {len(paths)} file{'s' if len(paths) != 1 else ''}{where} ({_size(total)}): {', '.join(names)}"
    )


def print_wrote(paths: Sequence[Path | str], folder: Path | None = None, *, json_mode: bool = False) -> None:
    """Print :func:`wrote_line`: on stdout, or with ``--json`` (stdout is JSON only) on stderr."""
    if json_mode:
        print(f"dad-hil: {wrote_line(paths, folder)}", file=sys.stderr)
    else:
        print(wrote_line(paths, folder))


def _size(n: int) -> str:
    """Bytes for people: 512 B, 5.6 MB."""
    if n < 1000:
        return f"{n} B"
    return f"{n / 1e3:.1f} kB" if n < 1_000_000 else f"{n / 1e6:.1f} MB"
