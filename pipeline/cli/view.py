"""``fourbar view RUN_DIR|report.json``: open a run's ``report.html`` in the web browser."""

from __future__ import annotations

import argparse
import os
import sys
import webbrowser
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..html import INDEX_FILE, PAGE_FILE


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view",
        help="open a run's interactive report.html (or a batch's index.html) in the web browser",
        description="Open the report.html of a run directory (given as the folder, its report.json or "
        "the page itself) with the system's web browser. The page is self-contained: it needs no "
        "network and works from the file.",
    )
    p.add_argument("run", metavar="RUN_DIR|report.json", help="a run directory, or a file in it")
    p.add_argument("--no-open", action="store_true", help="print the page's path instead of opening it")
    return p


def page_path(arg: str) -> Path:
    """The ``report.html`` of a run given as its folder, its ``report.json`` or the page itself, or
    the ``index.html`` of a batch's output folder (raises :class:`InputError` naming what is wrong)."""
    p = Path(arg)
    if not arg or not p.exists():
        raise InputError("RUN_DIR", f"{arg!r} does not exist; give a run directory or its report.json")
    if p.is_dir():
        page = p / PAGE_FILE
        if not page.is_file() and (p / INDEX_FILE).is_file():  # a batch's output folder
            page = p / INDEX_FILE
    elif p.name in (PAGE_FILE, INDEX_FILE):  # a run's page, or a batch's index, given itself
        page = p
    elif p.suffix == ".json":
        page = p.parent / PAGE_FILE
    else:
        raise InputError("RUN_DIR", f"{arg} is neither a run directory, its report.json or report.html, "
                         f"nor a batch's {INDEX_FILE}")
    if not page.is_file():
        runs = sorted(d for d in page.parent.glob(f"*/{PAGE_FILE}"))
        hint = (f"; it holds run directories, e.g. {runs[-1].parent}" if runs
                else " (a run directory of `fourbar run`, made by this version, has one)")
        raise InputError("RUN_DIR", f"{page.parent} has no {PAGE_FILE}{hint}")
    if not os.access(page, os.R_OK):
        raise InputError("RUN_DIR", f"cannot read {page}")
    return page.resolve()


def run(args: argparse.Namespace) -> int:
    page = page_path(args.run)
    if args.no_open:
        print(page)
        return 0
    if not webbrowser.open(page.as_uri()):
        print(page)
        print("fourbar view: no web browser found; open the file above", file=sys.stderr)
    return 0
