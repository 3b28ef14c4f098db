"""Measure a live two-process graph (not a test): `mvg-ros up` + `mvg-ros run --live`, in a private netns.

    .venv/bin/python test/live_probe.py BAG [--nodes stereo] [--rate 1] [--rounds 3] [--no-profile]

The node process (``mvg-ros up --nodes NODES --use-sim-time``) and the player / recorder
(``mvg-ros run BAG --live --rate R --record /stereo/disparity --record /stereo/points2``) run in one
private network namespace (:mod:`netns`), so DDS crosses a process boundary on this machine only.
Each round prints the recorded counts and the losses of the run's summary; ``--no-profile`` sets
``MVG_ROS_FASTDDS_PROFILE=0`` (Fast DDS defaults instead of mvg_ros/ros/fastdds_localhost.xml).
"""

from __future__ import annotations

import argparse
import os
import random
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

from netns import child_env, netns_command

ROOT = Path(__file__).resolve().parents[1]


def one_round(bag: str, nodes: str, rate: float, profile: bool, record: list[str]) -> str:
    mvg = shlex.quote(str(Path(sys.executable).with_name('mvg-ros')))
    env = child_env()
    env['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
    if not profile:
        env['MVG_ROS_FASTDDS_PROFILE'] = '0'
        for var in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
            env.pop(var, None)
    with tempfile.TemporaryDirectory(prefix='mvg_live_probe_') as tmp:
        out = Path(tmp) / 'out'
        records = ' '.join(f'--record {t}' for t in record)
        script = (
            f'{mvg} up --nodes {nodes} --use-sim-time > {tmp}/up.log 2>&1 & UP=$!; sleep 4; '
            f'{mvg} run {shlex.quote(bag)} --live --rate {rate} --out {out} --no-progress {records} '
            f'--wait 15; kill -INT $UP; wait $UP'
        )
        proc = subprocess.run(netns_command(['sh', '-c', script]), env=env, capture_output=True, text=True,
                              timeout=600, check=False)  # fmt: skip
    keep = [line.strip() for line in proc.stdout.splitlines() if any(t in line for t in (*record, 'lost:'))]
    return '; '.join(keep) or (proc.stdout + proc.stderr)[-500:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('bag')
    parser.add_argument('--nodes', default='stereo')
    parser.add_argument('--rate', type=float, default=1.0)
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--no-profile', dest='profile', action='store_false')
    parser.add_argument('--record', nargs='*', default=['/stereo/disparity', '/stereo/points2'])
    args = parser.parse_args()
    for k in range(args.rounds):
        load = os.getloadavg()[0]
        result = one_round(args.bag, args.nodes, args.rate, args.profile, args.record)
        state = 'on' if args.profile else 'off'
        print(f'round {k + 1} (profile {state}, load {load:.2f}): {result}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
