"""Command-line helpers shared by the package's and the benchmarks' scripts."""

from __future__ import annotations

import argparse


def parser_from_doc(prog: str, doc: str) -> argparse.ArgumentParser:
    """A parser whose --help shows a module docstring as written: its first paragraph as the
    description, the rest (usage examples, notes) as the epilog."""
    description, _, epilog = doc.partition("\n\n")
    return argparse.ArgumentParser(
        prog=prog, description=description, epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter
    )
