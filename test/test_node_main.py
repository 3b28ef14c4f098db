"""spin_node: SIGTERM and SIGINT end the node cleanly (destroy_node runs, exit 0); bad input exits 1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

SCRIPT = '''
import pathlib, sys
from rclpy.node import Node
from mvg_ros.errors import ParameterError
from mvg_ros.ros.node_main import spin_node

OUT = pathlib.Path(sys.argv[1])

class Probe(Node):
    def __init__(self):
        super().__init__('spin_node_probe')
        if sys.argv[2] == 'bad':
            raise ParameterError('parameter queue_size: 0 is below 1')
        self.create_timer(0.05, lambda: (OUT / 'ready').write_text('spinning'))

    def destroy_node(self):
        (OUT / 'destroyed').write_text('yes')
        super().destroy_node()

sys.exit(spin_node(Probe, sys.argv))
'''


def start(tmp_path, mode='good'):
    script = tmp_path / 'probe.py'
    script.write_text(SCRIPT)
    return subprocess.Popen(
        [sys.executable, str(script), str(tmp_path), mode],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ),
    )


def wait_for(path, proc, limit_s=60.0):
    """Readiness wait (not a timing assertion): the child writes `ready` once it spins."""
    deadline = time.monotonic() + limit_s
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, 'child never started spinning'
        time.sleep(0.05)


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_signal_is_a_clean_shutdown(tmp_path, sig):
    proc = start(tmp_path)
    wait_for(tmp_path / 'ready', proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert (tmp_path / 'destroyed').read_text() == 'yes'
    assert 'Traceback' not in err


def test_bad_input_exits_1_with_one_line(tmp_path):
    proc = start(tmp_path, 'bad')
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert err.strip().splitlines()[-1] == 'Probe: error: parameter queue_size: 0 is below 1'
    assert 'Traceback' not in err
