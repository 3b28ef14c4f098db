"""Spawn processes ONLY inside a private network namespace (the only way tests start DDS graphs).

``unshare -n sh -c 'ip link set lo up; exec CMD'`` gives the command its own network stack with
just a loopback interface: DDS discovery and traffic of everything it starts (it and its
children share the namespace) can never leave it, nor meet another test run or a robot.
If the machine does not permit ``unshare -n`` (no root / no user namespaces), the calling test
is skipped with the reason.

Usage in a test::

    from netns import popen_in_netns, run_in_netns
    proc = run_in_netns([sys.executable, '-m', 'mvg_ros.cli', 'run', ...], timeout=60)

Children get the test's environment (conftest sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and
a random ROS_DOMAIN_ID) plus this folder on PYTHONPATH so ``relay_nodes:InvertNode`` imports.
"""

import functools
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest

__all__ = [
    'netns_available',
    'require_netns',
    'netns_command',
    'netns_tmpfs_command',
    'child_env',
    'popen_in_netns',
    'run_in_netns',
    'python_cmd',
]

TEST_DIR = Path(__file__).resolve().parent
_SETUP = 'ip link set lo up && exec "$@"'


@functools.cache
def netns_available() -> tuple[bool, str]:
    """(True, '') if ``unshare -n`` works here, else (False, why)."""
    for tool in ('unshare', 'ip'):
        if shutil.which(tool) is None:
            return False, f'{tool} not found on PATH'
    try:
        proc = subprocess.run(
            netns_command(['true']), capture_output=True, text=True, timeout=20, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f'unshare -n failed: {exc}'
    if proc.returncode != 0:
        return False, f'unshare -n not permitted here: {proc.stderr.strip() or proc.returncode}'
    return True, ''


def require_netns() -> None:
    """Skip the calling test if a private network namespace cannot be created."""
    ok, why = netns_available()
    if not ok:
        pytest.skip(f'multi-process DDS tests need a private network namespace: {why}')


def netns_command(cmd: Sequence[str]) -> list[str]:
    """argv running ``cmd`` in a fresh network namespace with loopback up (exec: same PID)."""
    return ['unshare', '-n', 'sh', '-c', _SETUP, 'sh', *map(str, cmd)]


def netns_tmpfs_command(cmd: Sequence[str], mount_dir, size: str, read_only: bool = False) -> list[str]:
    """argv running ``cmd`` in a fresh network *and mount* namespace with a ``size`` tmpfs at ``mount_dir``.

    The tmpfs (e.g. ``'2m'``: a small disk that fills up; ``read_only``: a read-only file
    system) exists only inside the namespace and vanishes with it, so ``cmd`` must copy out
    whatever the test wants to keep.
    """
    options = f'size={size}' + (',ro' if read_only else '')
    setup = f'ip link set lo up && mount -t tmpfs -o {options} tmpfs "$0" && exec "$@"'
    return ['unshare', '-m', '-n', 'sh', '-c', setup, str(mount_dir), *map(str, cmd)]


def child_env(**extra: str) -> dict[str, str]:
    """The test environment for a child, with test/ prepended to PYTHONPATH."""
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(TEST_DIR), env.get('PYTHONPATH', '')) if p)
    env['PYTHONUNBUFFERED'] = '1'
    env.update(extra)
    return env


def popen_in_netns(cmd: Sequence[str], **kwargs) -> subprocess.Popen:
    """Start ``cmd`` in its own network namespace (skips the test if impossible).

    The returned process *is* the command (``unshare`` and ``sh`` exec it), so
    ``proc.send_signal(signal.SIGINT)`` reaches it directly.
    """
    require_netns()
    kwargs.setdefault('env', child_env())
    kwargs.setdefault('preexec_fn', _default_signals)
    return subprocess.Popen(netns_command(cmd), **kwargs)


def _default_signals() -> None:
    """In the child before exec: SIGINT back to its default action. A test run started in the
    background of a non-interactive shell ignores SIGINT, children inherit that, and Python then
    installs no KeyboardInterrupt handler: a SIGINT test would see the command run to its end."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_in_netns(cmd: Sequence[str], timeout: float = 60, **kwargs) -> subprocess.CompletedProcess:
    """Run ``cmd`` to completion in its own network namespace; output captured as text.

    The command gets its own process group; on timeout the whole group (the command and
    everything it started) is killed and the test fails with the output so far.
    """
    require_netns()
    kwargs.setdefault('env', child_env())
    proc = subprocess.Popen(
        netns_command(cmd),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **kwargs,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f'{" ".join(map(str, cmd))} did not finish in {timeout} s\nstdout: {out}\nstderr: {err}')
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def signal_after_line(cmd: Sequence[str], marker: str, signum: int, timeout: float = 30) -> tuple[int, str]:
    """Start ``cmd`` in the namespace, send ``signum`` once a stdout line starts with ``marker``.

    Returns (exit status, stderr). Fails the test if the command ends before printing the marker;
    the process is killed if it outlives ``timeout`` s after the signal.
    """
    proc = popen_in_netns(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith(marker):
                break
        else:
            command = ' '.join(map(str, cmd))
            pytest.fail(f'{command} ended before {marker!r}: {proc.wait()} {proc.stderr.read()}')
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def python_cmd(*args: str) -> list[str]:
    """``[python, *args]`` with the interpreter running the tests (the project's venv)."""
    return [sys.executable, *args]
