"""`mvg-ros bench NAME`: dispatch to mvg_ros.bench.NAME (each provides add_arguments and run)."""

from __future__ import annotations

import argparse
import importlib

BENCHES = {
    'convert': 'image / point-cloud message conversion against a plain bytes copy',
    'synth': 'rendering one synthetic stereo frame with ground truth',
    'stereo': 'disparity node (real messages and sync) against raw OpenCV on the same frames',
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register one sub-parser per benchmark."""
    sub = parser.add_subparsers(dest='bench', required=True, metavar='{' + ','.join(BENCHES) + '}')
    for name, help_text in BENCHES.items():
        module = importlib.import_module(f'mvg_ros.bench.{name}')
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark."""
    return int(importlib.import_module(f'mvg_ros.bench.{args.bench}').run(args) or 0)
