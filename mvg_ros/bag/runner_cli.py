"""`mvg-ros run BAG --out OUT_BAG`: replay a bag through nodes (lockstep, sim time) or live over DDS.

Default (lockstep): the nodes run in this process on one private context; the output bag is
deterministic (same bag -> byte-identical output). ``--live``: the bag is published over DDS at
``--rate`` x real time with ``/clock`` for nodes in this process (``--nodes``) or in others
(e.g. ``mvg-ros up``); the output bag holds what was received, stamped with sim time.
"""

from __future__ import annotations

import argparse
import sys

from mvg_ros.errors import ParameterError
from mvg_ros.ros.up import DEFAULT_NODES, check_namespace, parse_node_list
from mvg_ros.topics import NAMESPACE

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros run`."""
    parser.add_argument('bag', metavar='BAG', help='input bag (rosbag2 dir, .mcap, .db3 or ROS 1 .bag)')
    parser.add_argument('--out', required=True, metavar='OUT_BAG', help='output rosbag2 directory (MCAP)')
    parser.add_argument('--params', metavar='FILE.yaml', help='ROS 2 parameter file for the nodes')
    parser.add_argument(
        '--nodes',
        default=None,
        help=f'comma-separated registry names or module:Class (default {DEFAULT_NODES}; --live: none)',
    )
    parser.add_argument('--namespace', default=NAMESPACE, help='namespace of the nodes (default %(default)s)')
    parser.add_argument('--remap', action='append', default=[], metavar='FROM:=TO', help='topic remapping')
    parser.add_argument(
        '--exclude', action='append', default=[], metavar='TOPIC', help='node output topic not to record'
    )
    parser.add_argument('--overwrite', action='store_true', help='replace an existing output bag')
    parser.add_argument(
        '--compress', action='store_true', help='zstd-compressed MCAP chunks (clouds shrink several-fold)'
    )
    parser.add_argument(
        '--tf',
        action=argparse.BooleanOptionalAction,
        default=None,
        help='record the derived /tf_static and /tf (default: when a node publishes odom; live: in-process)',
    )
    parser.add_argument(
        '--camera-info',
        metavar='LEFT.yaml,RIGHT.yaml',
        help="replace the bag's left and right camera_info with these calibration files "
        '(camera_calibration_parsers YAML, e.g. from mvg-ros calibrate); headers kept',
    )
    parser.add_argument(
        '--concurrent',
        action='store_true',
        help='lockstep: run the callbacks of different nodes in one step on a thread per node '
        '(the same recording; on 2 cores the card graph replays 5-10 %% slower so)',
    )
    parser.add_argument(
        '--processes',
        action='store_true',
        help='lockstep: nodes that exchange no topic (stereo, odometry) run in processes of their own, '
        'on both cores (per topic the same recording)',
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument(
        '--linger',
        type=float,
        default=1.0,
        help='seconds recorded after the last message (lockstep: sim time advanced so periodic '
        'outputs such as /diagnostics cover the whole bag; --live: wall time); default 1.0',
    )
    live = parser.add_argument_group('live mode')
    live.add_argument('--live', action='store_true', help='publish over DDS in real time (no lockstep)')
    live.add_argument('--rate', type=float, default=1.0, help='--live: playback rate factor (default 1.0)')
    live.add_argument(
        '--record',
        action='append',
        default=[],
        metavar='TOPIC',
        help='--live: also record this topic (default without --nodes: every topic not in the bag)',
    )
    live.add_argument(
        '--reliable',
        action='store_true',
        help='--live: reliable keep-all QoS end to end (player, in-process nodes); for nodes in other '
        'processes start them with the same (mvg-ros up --reliable)',
    )
    live.add_argument(
        '--wait',
        type=float,
        default=1.0,
        help='--live: discovery seconds before playing (with --record: at most, until those are matched)',
    )


def run(args: argparse.Namespace) -> int:
    """Run the replay, print the summary; 0 on success."""
    for option in ('linger', 'wait'):
        if getattr(args, option) < 0:
            raise ParameterError(f'--{option} {getattr(args, option)}: must be >= 0 s')
    # an empty --nodes '' names nothing: refused, not the defaults
    names = parse_node_list(DEFAULT_NODES if args.nodes is None else args.nodes)
    check_namespace(args.namespace)
    if args.processes and not args.live and not args.concurrent:
        from mvg_ros.bag.worker_spawn import prestart

        prestart(names[1:])  # the workers import while this process does (the first node runs here)
    from mvg_ros.bag.runner import play_live, run_bag
    common = dict(
        params_file=args.params,
        namespace=args.namespace,
        remaps=args.remap,
        progress=not args.no_progress,
        overwrite=args.overwrite,
        exclude=args.exclude,
        compress=args.compress,
        tf=args.tf,
        camera_info=args.camera_info,
    )
    if args.live:
        if args.concurrent or args.processes:
            print('mvg-ros run: --concurrent/--processes apply to a lockstep run; ignored', file=sys.stderr)
        summary = play_live(
            args.bag,
            args.out,
            nodes=args.nodes,
            rate=args.rate,
            record=args.record,
            wait_s=args.wait,
            linger_s=args.linger,
            reliable=args.reliable,
            **common,
        )
    else:
        if args.concurrent and args.processes:
            raise ParameterError('--concurrent and --processes: give one of them')
        if args.record or args.rate != 1.0 or args.reliable:
            print('mvg-ros run: --rate/--record/--reliable only apply with --live; ignored', file=sys.stderr)
        nodes = DEFAULT_NODES if args.nodes is None else args.nodes
        if args.processes:
            from mvg_ros.bag.process_run import run_bag_processes

            summary = run_bag_processes(args.bag, args.out, nodes, tail_s=args.linger, **common)
        else:
            concurrent = args.concurrent
            summary = run_bag(args.bag, args.out, nodes, tail_s=args.linger, concurrent=concurrent, **common)
    print(summary.format())
    if summary.silent and not summary.live:  # the diagnostics above say why
        print(
            f'mvg-ros run: error: no output from {", ".join(summary.silent)} (only /diagnostics); '
            'see its diagnostics in the summary',
            file=sys.stderr,
        )
        return 1
    return 0
