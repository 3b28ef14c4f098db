"""mvg-ros batch defects: a misspelt gate metric, a misspelt --grid key, a --scheduler that is not Dask."""

import contextlib
import io
import json
import socket
import threading
import time

import pytest

from mvg_ros import cli
from mvg_ros.bag.batch_gate import Tolerance, check_metric_names, compare, load_tolerances
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.synth import SynthConfig
from mvg_ros.errors import ParameterError


def _main(argv):
    """(exit status, stdout, stderr) of `mvg-ros ARGV` run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('fixes') / 'corridor'
    write_bag(path, SynthConfig(scene='corridor', frames=6, width=96, height=72, seed=3), progress=False)
    return path


BASELINE_ROWS = [
    {'bag': 'corridor', 'param_set': 'default', 'status': 'ok', 'error': '', 'wall_s': 1.0,
     'ate_rmse_m': 0.01, 'drift_trans_pct': 2.0, 'bad1_pct': 5.0},
]  # fmt: skip


def _baseline(tmp_path, rows=BASELINE_ROWS):
    old = tmp_path / 'old'
    old.mkdir()
    (old / 'results.json').write_text(json.dumps({'columns': [], 'rows': rows}))
    return old


# ------------------------------------------------------------------------------------------ 1: the gate


def test_gate_refuses_a_misspelt_metric_in_one_line_before_any_work(tmp_path):
    tol = tmp_path / 't.yaml'
    tol.write_text('ate_rmse: 0.005\n')
    out = tmp_path / 'o'
    rc, _, err = _main(['batch', tmp_path / 'nope', '--out', out, '--baseline', _baseline(tmp_path),
                        '--tolerance', tol, '--no-progress'])  # fmt: skip
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert '--tolerance' in lines[0] and "'ate_rmse'" in lines[0]
    assert "did you mean 'ate_rmse_m'" in lines[0]
    assert 'accepted:' in lines[0] and 'drift_trans_pct' in lines[0]
    assert not out.exists()  # nothing ran


def test_gate_names_check_accepts_known_metrics_and_the_wildcard(tmp_path):
    tol = tmp_path / 't.yaml'
    tol.write_text("ate_rmse_m: 0.005\noptimized_ate_rmse_m: 10%\n'*': 0%\n")
    tolerances = load_tolerances(tol)
    rows = [{**BASELINE_ROWS[0], 'optimized_ate_rmse_m': 0.02}]
    check_metric_names(tolerances, rows, tol)  # no error
    with pytest.raises(ParameterError, match=r"'bad9_pct'.*accepted: .*bad1_pct"):
        check_metric_names({'bad9_pct': Tolerance(1.0)}, rows, tol)


def test_gate_fails_when_nothing_is_compared():
    cur = [dict(BASELINE_ROWS[0])]
    base = [{**BASELINE_ROWS[0], 'ate_rmse_m': None}]  # the baseline had no value (NaN)
    gate = compare(base, cur, {'ate_rmse_m': Tolerance(0.1)})
    assert gate.compared == 0 and not gate.regressions
    assert not gate.passed
    assert any('nothing compared' in n for n in gate.notes)
    assert compare(BASELINE_ROWS, cur, {'ate_rmse_m': Tolerance(0.1)}).passed


# ------------------------------------------------------------------------------------------- 2: --grid


def test_a_misspelt_grid_key_warns_with_did_you_mean(bag, tmp_path):
    grid = tmp_path / 'grid.yaml'
    grid.write_text('uniqueness_ratoi: [5.0, 60.0]\n')
    rc, _, err = _main(['batch', bag, '--out', tmp_path / 'o', '--nodes', 'disparity', '--grid', grid,
                        '--workers', 1, '--no-progress'])  # fmt: skip
    assert rc == 0, err
    warnings = [line for line in err.splitlines() if 'warning' in line]
    assert len(warnings) == 1, err
    assert f'--grid {grid}' in warnings[0] and "'uniqueness_ratoi'" in warnings[0]
    assert "did you mean 'uniqueness_ratio'?" in warnings[0]


# ---------------------------------------------------------------------------------------- 3: --scheduler


@contextlib.contextmanager
def _fake_service(reply: bytes | None):
    """A TCP server on 127.0.0.1 that is not Dask: sends ``reply`` to each client (None: stays silent)."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(('127.0.0.1', 0))
    server.listen(8)
    server.settimeout(0.2)
    stop = threading.Event()
    conns = []

    def serve():
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            conns.append(conn)
            if reply is not None:
                with contextlib.suppress(OSError):
                    conn.sendall(reply)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f'tcp://127.0.0.1:{server.getsockname()[1]}'
    finally:
        stop.set()
        thread.join(timeout=2)
        for conn in conns:
            conn.close()
        server.close()


@pytest.mark.parametrize(
    'reply',
    [b'\xff' * 64 + b'HTTP/1.1 400 Bad Request\r\n\r\n', b'SSH-2.0-OpenSSH_9.6\r\n', None],
    ids=['garbage', 'ssh-banner', 'silent'],
)
def test_a_scheduler_address_that_is_not_dask_fails_in_one_line(bag, tmp_path, reply, monkeypatch):
    from mvg_ros.bag import batch

    monkeypatch.setattr(batch, 'SCHEDULER_TIMEOUT_S', 3.0, raising=False)
    with _fake_service(reply) as address:
        t0 = time.monotonic()
        rc, _, err = _main(['batch', bag, '--out', tmp_path / 'o', '--nodes', 'disparity',
                            '--scheduler', address, '--no-progress'])  # fmt: skip
        took = time.monotonic() - t0
    assert rc == 1
    errors = [line for line in err.splitlines() if 'error' in line]
    assert len(errors) == 1 and 'Traceback' not in err, err
    assert f'--scheduler {address}' in errors[0] and 'Dask scheduler' in errors[0]
    assert took < 20, took
