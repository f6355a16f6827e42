"""``fourbar inspect FILE.mcap``: what ``mcap info`` shows, plus the motion; salvage of damaged files."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ..errors import InputError
from ..paths import output_file, same_file
from ..report import dumps


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "inspect",
        help="summarise an MCAP motion log (channels, counts, metadata, the motion); salvage damaged files",
        description="Show what `mcap info` shows (library, channels, schemas, message counts, time range, "
        "chunk compression, metadata, attachments) and a summary of the motion (crank range, largest "
        "loop gap, targets and whether each was reached). A damaged or truncated file is reported with "
        "what could still be read, and the command exits with status 2.",
    )
    p.add_argument("file", metavar="FILE.mcap", help="the MCAP file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--plot", metavar="OUT.png", help="draw crank angle over time and the coupler path with "
                   "the targets (from the file alone)")
    p.add_argument("--recover", metavar="OUT.mcap", help="write a clean, indexed file of everything that "
                   "could be read")
    return p


#: The one format ``--plot`` writes (:func:`~pipeline.inspection.plot_motion`).
PLOT_SUFFIX = ".png"


def plot_file(path: str) -> str:
    """``--plot``'s file: writable (:func:`~pipeline.paths.output_file`) and named ``*.png``, so that
    another extension is refused up front rather than by the plotting library after ``--recover`` has
    written its file. Returns ``path``; raises :class:`InputError` naming ``--plot``."""
    output_file(path, "--plot")
    if not path.lower().endswith(PLOT_SUFFIX):
        raise InputError("--plot", f"cannot write {path}: the plot is a PNG image; give a file name "
                         f"ending in {PLOT_SUFFIX}")
    return path


def run(args: argparse.Namespace) -> int:
    from ..inspection import format_report, inspect_mcap, plot_motion, recover

    if args.recover is not None:  # checked before anything is written
        output_file(args.recover, "--recover")
    if args.plot is not None:
        plot_file(args.plot)
        if same_file(args.plot, args.file):
            raise InputError("--plot", "must name a new file, not the input")
        if args.recover is not None and same_file(args.plot, args.recover):
            raise InputError("--plot", f"names the same file as --recover ({args.recover}); give each "
                             "its own file")
    rep, contents = inspect_mcap(args.file)
    out: dict[str, Any] = rep.to_json()
    notes = []
    if args.plot and rep.motion is None and rep.intact:  # before --recover writes anything
        raise InputError("--plot", f"nothing to plot: {rep.no_motion()}")
    if args.recover:
        try:
            n = recover(contents, args.recover)
        except OSError as e:
            raise InputError("--recover", f"cannot write {args.recover!r}: {e.strerror or e}") from None
        out["recovered"] = {"path": args.recover, "messages": n}
        notes.append(f"recovered {n} messages to {args.recover}")
    if args.plot:
        if rep.motion is None:
            notes.append(f"no plot: {rep.no_motion()}")
        else:
            try:
                plot_motion(contents, args.plot)
            except OSError as e:
                raise InputError("--plot", f"cannot write {args.plot!r}: {e.strerror or e}") from None
            out["plot"] = args.plot
            notes.append(f"plot written to {args.plot}")
    if args.json:
        print(dumps(out))
    else:
        print(format_report(rep))
        for n_ in notes:
            print(n_)
    if not rep.intact:
        first = rep.problems[0] if rep.problems else "damaged"
        hint = "" if args.recover else "; --recover OUT.mcap writes a clean file of what could be read"
        print(f"fourbar inspect: damaged file {args.file}: {first} ({rep.message_count} messages readable)"
              f"{hint}", file=sys.stderr)
        return 2
    return 0
