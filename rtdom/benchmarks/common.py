"""Benchmark-only plumbing: the shared command line. Statistics and reports: :mod:`rtdom.stats`."""

from __future__ import annotations

import argparse


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the shared ``--json PATH`` flag."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", metavar="PATH", default=None, help="also write the figures as JSON")
    return p
