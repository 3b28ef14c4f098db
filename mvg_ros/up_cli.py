"""`mvg-ros up`: start chosen nodes live in one process (:func:`mvg_ros.ros.up.serve`) or one each.

``--processes``: a process per node (:func:`mvg_ros.ros.up.serve_processes`).

The command layer: ``--foxglove [HOST:]PORT`` also serves the graph to Foxglove over a
WebSocket (:mod:`mvg_ros.viz`), wired into the running graph through ``serve``'s ``attach`` hook.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from mvg_ros.errors import ParameterError
from mvg_ros.ros.up import add_node_arguments, serve, serve_processes

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros up`."""
    add_node_arguments(parser)
    parser.add_argument(
        '--foxglove',
        metavar='[HOST:]PORT',
        help='also serve the graph to Foxglove over a WebSocket (e.g. 8765 = 127.0.0.1:8765; mvg_ros/viz)',
    )
    parser.add_argument(
        '--processes',
        action='store_true',
        help='each node in a process of its own, as a launch file starts them (no GIL between nodes)',
    )
    parser.add_argument('--report-facts', action='store_true', help=argparse.SUPPRESS)  # up --processes
    parser.add_argument(
        '--allow-remote',
        action='store_true',
        help='let --foxglove listen on an address that is not loopback (the server has no authentication)',
    )


def _foxglove_attach(address: tuple[str, int], use_sim_time: bool) -> Callable[..., Any]:
    """The ``attach`` hook of :func:`serve` that starts a Foxglove server and its live bridge."""

    def attach(context: Any, nodes: Sequence[Any]) -> tuple[Any, Callable[[], None]]:
        from mvg_ros.viz.bridge import FoxgloveBridge
        from mvg_ros.viz.foxglove import FoxgloveServer

        server = FoxgloveServer(*address, name='mvg-ros up', time=use_sim_time)
        try:
            bridge = FoxgloveBridge(context, server, list(nodes), use_sim_time=use_sim_time)
        except BaseException:
            server.stop()
            raise
        print(f'mvg-ros up: Foxglove WebSocket on {server.url}', file=sys.stderr, flush=True)

        def close() -> None:
            bridge.destroy()
            server.stop()

        return bridge.node, close

    return attach


def run(args: argparse.Namespace) -> int:
    """Start the nodes (and the Foxglove server) and spin until SIGINT / SIGTERM."""
    if args.processes:
        if args.foxglove is not None or args.threads is not None:
            raise ParameterError(
                '--processes: --foxglove and --threads apply to one process; '
                'serve Foxglove from another `mvg-ros up --foxglove` or `mvg-ros view`'
            )
        return serve_processes(
            args.nodes, args.namespace, args.params, args.remap, args.use_sim_time, args.reliable
        )
    attach = None
    if args.foxglove is not None:  # a bad address fails before any DDS participant exists
        from mvg_ros.viz.foxglove import parse_address

        address = parse_address(args.foxglove, allow_remote=args.allow_remote)
        attach = _foxglove_attach(address, args.use_sim_time)
    return serve(
        args.nodes,
        namespace=args.namespace,
        params_file=args.params,
        remaps=args.remap,
        use_sim_time=args.use_sim_time,
        threads=args.threads,
        reliable=args.reliable,
        attach=attach,
        report_facts=args.report_facts,
    )
